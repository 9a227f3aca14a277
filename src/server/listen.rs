//! What the listeners accept: connections with Nagle's algorithm off, at most so many at
//! once, a pause after a failed accept, and as many open files as the system lets the
//! process have.

use std::future::Future;
use std::io;
use std::pin::Pin;
use std::sync::Arc;
use std::task::{Context, Poll};
use std::time::Duration;

use tokio::io::{AsyncRead, AsyncWrite, ReadBuf};
use tokio::net::{TcpListener, TcpStream};
use tokio::sync::{OwnedSemaphorePermit, Semaphore};

/// How long a listener waits after a failed accept. Out of file descriptors, the
/// connection stays in the backlog and the next accept fails at once: without a pause,
/// the loop would spin a core until a connection closes.
pub const ACCEPT_BACKOFF: Duration = Duration::from_millis(50);

/// The connections a listener holds open at once (`max_connections`): past it, it
/// accepts no more until one closes (they wait in the kernel's backlog), and its files
/// stay under the process's limit.
#[derive(Debug, Clone)]
pub struct Connections(Arc<Semaphore>);

impl Connections {
    /// At most `n` at once.
    pub fn new(n: usize) -> Connections {
        Connections(Arc::new(Semaphore::new(n.min(Semaphore::MAX_PERMITS))))
    }

    /// A place for one more, once there is one.
    pub async fn admit(&self) -> OwnedSemaphorePermit {
        loop {
            if let Ok(p) = self.0.clone().acquire_owned().await {
                return p;
            }
            // never closed: this does not happen
            tokio::time::sleep(ACCEPT_BACKOFF).await;
        }
    }
}

type Admitting = Pin<Box<dyn Future<Output = OwnedSemaphorePermit> + Send>>;

/// The accepted connections of a listener, Nagle's algorithm off: a pose batch is a few
/// hundred bytes, and one held back for the acknowledgement of the last costs a vehicle
/// up to the peer's delayed-ACK time. (tonic's `tcp_nodelay` applies only to the
/// listeners it binds itself, not to an incoming stream such as this one; and tonic
/// goes straight on after an accept error, which [`ACCEPT_BACKOFF`] is for.) Each holds
/// its place among the listener's [`Connections`] until it closes.
pub struct Accepting {
    listener: TcpListener,
    connections: Connections,
    admitting: Option<Admitting>,
    permit: Option<OwnedSemaphorePermit>,
    pause: Option<Pin<Box<tokio::time::Sleep>>>,
}

impl Accepting {
    /// The connections of `listener`, at most as many at once as `connections` allows.
    pub fn new(listener: TcpListener, connections: Connections) -> Accepting {
        Accepting {
            listener,
            connections,
            admitting: None,
            permit: None,
            pause: None,
        }
    }
}

impl tokio_stream::Stream for Accepting {
    type Item = io::Result<Counted>;

    fn poll_next(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<Option<Self::Item>> {
        if let Some(pause) = self.pause.as_mut() {
            if pause.as_mut().poll(cx).is_pending() {
                return Poll::Pending;
            }
            self.pause = None;
        }
        if self.permit.is_none() {
            let connections = self.connections.clone();
            let admitting = self
                .admitting
                .get_or_insert_with(|| Box::pin(async move { connections.admit().await }));
            match admitting.as_mut().poll(cx) {
                Poll::Ready(p) => {
                    self.admitting = None;
                    self.permit = Some(p);
                }
                Poll::Pending => return Poll::Pending,
            }
        }
        match self.listener.poll_accept(cx) {
            Poll::Ready(Ok((stream, _))) => {
                if let Err(e) = stream.set_nodelay(true) {
                    tracing::debug!("TCP_NODELAY on an accepted connection: {e}");
                }
                let permit = self.permit.take();
                Poll::Ready(Some(Ok(Counted {
                    io: stream,
                    _permit: permit,
                })))
            }
            Poll::Ready(Err(e)) => {
                tracing::warn!("accept: {e}");
                self.pause = Some(Box::pin(tokio::time::sleep(ACCEPT_BACKOFF)));
                Poll::Ready(Some(Err(e)))
            }
            Poll::Pending => Poll::Pending,
        }
    }
}

/// An accepted connection, holding its place among its listener's [`Connections`].
#[derive(Debug)]
pub struct Counted {
    io: TcpStream,
    _permit: Option<OwnedSemaphorePermit>,
}

impl Counted {
    /// The connection.
    pub fn stream(&self) -> &TcpStream {
        &self.io
    }
}

impl AsyncRead for Counted {
    fn poll_read(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &mut ReadBuf<'_>,
    ) -> Poll<io::Result<()>> {
        Pin::new(&mut self.io).poll_read(cx, buf)
    }
}

impl AsyncWrite for Counted {
    fn poll_write(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &[u8],
    ) -> Poll<io::Result<usize>> {
        Pin::new(&mut self.io).poll_write(cx, buf)
    }

    fn poll_flush(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        Pin::new(&mut self.io).poll_flush(cx)
    }

    fn poll_shutdown(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        Pin::new(&mut self.io).poll_shutdown(cx)
    }

    fn poll_write_vectored(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        bufs: &[io::IoSlice<'_>],
    ) -> Poll<io::Result<usize>> {
        Pin::new(&mut self.io).poll_write_vectored(cx, bufs)
    }

    fn is_write_vectored(&self) -> bool {
        self.io.is_write_vectored()
    }
}

impl tonic::transport::server::Connected for Counted {
    type ConnectInfo = tonic::transport::server::TcpConnectInfo;

    fn connect_info(&self) -> Self::ConnectInfo {
        self.io.connect_info()
    }
}

/// Raises the process's soft limit of open files to its hard limit (Linux's default soft
/// limit, 1024, is a thousand vehicles' connections: the server's `max_sessions`
/// default). Returns the limit now in force.
pub fn raise_open_files() -> std::io::Result<u64> {
    #[cfg(unix)]
    {
        let mut limit = libc::rlimit {
            rlim_cur: 0,
            rlim_max: 0,
        };
        // SAFETY: `limit` is a valid `rlimit` to write for the call's duration.
        if unsafe { libc::getrlimit(libc::RLIMIT_NOFILE, &mut limit) } != 0 {
            return Err(std::io::Error::last_os_error());
        }
        if limit.rlim_cur < limit.rlim_max {
            let raised = libc::rlimit {
                rlim_cur: limit.rlim_max,
                rlim_max: limit.rlim_max,
            };
            // SAFETY: `raised` is a valid `rlimit` for the call's duration; a soft limit
            // up to the hard one is every process's to set.
            if unsafe { libc::setrlimit(libc::RLIMIT_NOFILE, &raised) } != 0 {
                return Err(std::io::Error::last_os_error());
            }
            limit = raised;
        }
        Ok(limit.rlim_cur)
    }
    #[cfg(not(unix))]
    {
        Err(std::io::Error::new(
            std::io::ErrorKind::Unsupported,
            "open-file limits are Unix's",
        ))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tokio_stream::StreamExt;

    #[tokio::test]
    async fn accepted_connections_have_nagle_off_and_wait_for_a_place() {
        let listener = TcpListener::bind("127.0.0.1:0").await.expect("bind");
        let addr = listener.local_addr().expect("address");
        let mut incoming = Accepting::new(listener, Connections::new(1));
        let client = TcpStream::connect(addr).await.expect("connect");
        let accepted = incoming
            .next()
            .await
            .expect("a connection")
            .expect("accepted");
        assert!(accepted.stream().nodelay().expect("the option"));
        // one at a time: a second waits until the first closes
        let second = TcpStream::connect(addr).await.expect("connect");
        let waiting = tokio::time::timeout(Duration::from_millis(200), incoming.next()).await;
        assert!(waiting.is_err(), "a second while the first is open");
        drop(accepted);
        let again = incoming
            .next()
            .await
            .expect("a connection")
            .expect("accepted");
        assert_eq!(
            again.stream().peer_addr().ok(),
            second.local_addr().ok(),
            "the second, once the first closed"
        );
        drop(client);
    }

    #[test]
    fn the_open_file_limit_is_raised_to_the_hard_one() {
        let now = raise_open_files().expect("the limit");
        let mut limit = libc::rlimit {
            rlim_cur: 0,
            rlim_max: 0,
        };
        // SAFETY: as in `raise_open_files`
        assert_eq!(
            unsafe { libc::getrlimit(libc::RLIMIT_NOFILE, &mut limit) },
            0
        );
        assert_eq!(limit.rlim_cur, limit.rlim_max);
        assert_eq!(limit.rlim_cur, now);
    }
}
