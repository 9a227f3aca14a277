//! What the command-line clients (`replay`, `health`) need to reach a server that speaks
//! TLS, wants a client certificate, or a bearer token.

use std::path::PathBuf;

use anyhow::Context;
use clap::Args;
use tonic::metadata::{Ascii, MetadataValue};
use tonic::service::Interceptor;
use tonic::service::interceptor::InterceptedService;
use tonic::transport::{Certificate, Channel, ClientTlsConfig, Identity};

use driftless::server::proto::localization_client::LocalizationClient;

/// How to reach the server.
#[derive(Debug, Clone, Args)]
pub struct ClientArgs {
    /// The CA certificate (PEM) that signed an `https://` server's certificate.
    #[arg(long, env = "DRIFTLESS_CA")]
    pub ca: Option<PathBuf>,
    /// A client certificate (PEM), for a server that requires one (mTLS).
    #[arg(long, env = "DRIFTLESS_CLIENT_CERT", requires = "client_key")]
    pub client_cert: Option<PathBuf>,
    /// Its private key (PEM).
    #[arg(long, env = "DRIFTLESS_CLIENT_KEY", requires = "client_cert")]
    pub client_key: Option<PathBuf>,
    /// A bearer token sent with every call (a vehicle's, or an operator's).
    #[arg(long, env = "DRIFTLESS_TOKEN", hide_env_values = true)]
    pub token: Option<String>,
}

/// Adds `authorization: Bearer ...` to every call.
#[derive(Debug, Clone, Default)]
pub struct Bearer(Option<MetadataValue<Ascii>>);

impl Bearer {
    /// The header for `token`, if any.
    pub fn new(token: Option<&str>) -> anyhow::Result<Bearer> {
        token
            .map(|t| {
                format!("Bearer {}", t.trim())
                    .parse()
                    .context("--token: not a header value")
            })
            .transpose()
            .map(Bearer)
    }
}

impl Interceptor for Bearer {
    fn call(&mut self, mut r: tonic::Request<()>) -> Result<tonic::Request<()>, tonic::Status> {
        if let Some(v) = &self.0 {
            r.metadata_mut().insert("authorization", v.clone());
        }
        Ok(r)
    }
}

/// A localization client whose calls carry a token.
pub type Client = LocalizationClient<InterceptedService<Channel, Bearer>>;

impl ClientArgs {
    /// A connected channel to `url` (`http://` plaintext, `https://` with `--ca`).
    pub async fn channel(&self, url: &str) -> anyhow::Result<Channel> {
        let mut endpoint = Channel::from_shared(url.to_string())
            .with_context(|| format!("{url}: not a URL"))?
            .connect_timeout(std::time::Duration::from_secs(5));
        if url.starts_with("https://") {
            let ca = self
                .ca
                .as_ref()
                .context("an https:// server needs --ca (the CA that signed its certificate)")?;
            let pem = std::fs::read(ca).with_context(|| format!("--ca {}", ca.display()))?;
            let mut tls = ClientTlsConfig::new().ca_certificate(Certificate::from_pem(pem));
            if let (Some(cert), Some(key)) = (&self.client_cert, &self.client_key) {
                let cert = std::fs::read(cert)
                    .with_context(|| format!("--client-cert {}", cert.display()))?;
                let key = std::fs::read(key)
                    .with_context(|| format!("--client-key {}", key.display()))?;
                tls = tls.identity(Identity::from_pem(cert, key));
            }
            endpoint = endpoint.tls_config(tls).context("TLS")?;
        } else if self.ca.is_some() || self.client_cert.is_some() {
            anyhow::bail!("--ca and --client-cert are for an https:// server, not {url}");
        }
        endpoint
            .connect()
            .await
            .with_context(|| format!("connecting to {url}"))
    }

    /// A localization client on `url` whose calls carry `token` (else `--token`).
    pub async fn client(&self, url: &str, token: Option<&str>) -> anyhow::Result<Client> {
        let bearer = Bearer::new(token.or(self.token.as_deref()))?;
        Ok(LocalizationClient::with_interceptor(
            self.channel(url).await?,
            bearer,
        ))
    }
}
