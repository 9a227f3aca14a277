//! What the listeners accept: connections with Nagle's algorithm off, a pause after a
//! failed accept, and as many open files as the system lets the process have.

use std::pin::Pin;
use std::task::{Context, Poll};
use std::time::Duration;

use tokio::net::{TcpListener, TcpStream};

/// How long a listener waits after a failed accept. Out of file descriptors, the
/// connection stays in the backlog and the next accept fails at once: without a pause,
/// the loop would spin a core until a connection closes.
pub const ACCEPT_BACKOFF: Duration = Duration::from_millis(50);

/// The accepted connections of a listener, Nagle's algorithm off: a pose batch is a few
/// hundred bytes, and one held back for the acknowledgement of the last costs a vehicle
/// up to the peer's delayed-ACK time. (tonic's `tcp_nodelay` applies only to the
/// listeners it binds itself, not to an incoming stream such as this one; and tonic
/// goes straight on after an accept error, which [`ACCEPT_BACKOFF`] is for.)
pub struct Accepting {
    listener: TcpListener,
    pause: Option<Pin<Box<tokio::time::Sleep>>>,
}

impl Accepting {
    /// The connections of `listener`.
    pub fn new(listener: TcpListener) -> Accepting {
        Accepting {
            listener,
            pause: None,
        }
    }
}

impl tokio_stream::Stream for Accepting {
    type Item = std::io::Result<TcpStream>;

    fn poll_next(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<Option<Self::Item>> {
        if let Some(pause) = self.pause.as_mut() {
            if pause.as_mut().poll(cx).is_pending() {
                return Poll::Pending;
            }
            self.pause = None;
        }
        match self.listener.poll_accept(cx) {
            Poll::Ready(Ok((stream, _))) => {
                if let Err(e) = stream.set_nodelay(true) {
                    tracing::debug!("TCP_NODELAY on an accepted connection: {e}");
                }
                Poll::Ready(Some(Ok(stream)))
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
    async fn accepted_connections_have_nagle_off() {
        let listener = TcpListener::bind("127.0.0.1:0").await.expect("bind");
        let addr = listener.local_addr().expect("address");
        let mut incoming = Accepting::new(listener);
        let client = TcpStream::connect(addr).await.expect("connect");
        let accepted = incoming
            .next()
            .await
            .expect("a connection")
            .expect("accepted");
        assert!(accepted.nodelay().expect("the option"));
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
