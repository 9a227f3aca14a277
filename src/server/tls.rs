//! TLS of both ports (rustls with the ring provider): the server's certificate chain and
//! key, and optionally a CA whose client certificates every connection must present
//! (mutual TLS). gRPC goes through tonic's own TLS, HTTP through tokio-rustls; both are
//! made from the same files.

use std::path::Path;
use std::sync::Arc;

use tokio_rustls::rustls;
use tokio_rustls::rustls::pki_types::pem::PemObject;
use tokio_rustls::rustls::pki_types::{CertificateDer, PrivateKeyDer};

use super::ServeError;

/// The PEM files of the server's TLS, read and checked at start.
#[derive(Clone)]
pub struct TlsFiles {
    cert: Vec<u8>,
    key: Vec<u8>,
    client_ca: Option<Vec<u8>>,
}

impl std::fmt::Debug for TlsFiles {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("TlsFiles")
            .field("mtls", &self.client_ca.is_some())
            .finish_non_exhaustive()
    }
}

fn read(key: &str, path: &Path) -> Result<Vec<u8>, ServeError> {
    std::fs::read(path).map_err(|e| ServeError::Config(format!("{key}: cannot read it ({e})")))
}

fn certs(key: &str, pem: &[u8]) -> Result<Vec<CertificateDer<'static>>, ServeError> {
    let certs = CertificateDer::pem_slice_iter(pem)
        .collect::<Result<Vec<_>, _>>()
        .map_err(|e| ServeError::Config(format!("{key}: not PEM certificates ({e})")))?;
    if certs.is_empty() {
        return Err(ServeError::Config(format!("{key}: no certificate in it")));
    }
    Ok(certs)
}

/// The ring provider, as tonic's `tls-ring` uses: it builds without cmake on any CPU,
/// at the price of no post-quantum key exchange (which rustls marks deprecated).
#[allow(deprecated)]
fn provider() -> Arc<rustls::crypto::CryptoProvider> {
    Arc::new(rustls::crypto::ring::default_provider())
}

impl TlsFiles {
    /// Reads the certificate chain, its key and the client CA (for mTLS), and checks that
    /// they make a server configuration.
    pub fn load(cert: &Path, key: &Path, client_ca: Option<&Path>) -> Result<TlsFiles, ServeError> {
        let files = TlsFiles {
            cert: read("tls_cert_file", cert)?,
            key: read("tls_key_file", key)?,
            client_ca: client_ca
                .map(|p| read("tls_client_ca_file", p))
                .transpose()?,
        };
        files.rustls()?;
        Ok(files)
    }

    /// Are client certificates required?
    pub fn mutual(&self) -> bool {
        self.client_ca.is_some()
    }

    /// The rustls configuration of the HTTP port (ALPN h2 and http/1.1).
    fn rustls(&self) -> Result<rustls::ServerConfig, ServeError> {
        let chain = certs("tls_cert_file", &self.cert)?;
        let key = PrivateKeyDer::from_pem_slice(&self.key)
            .map_err(|e| ServeError::Config(format!("tls_key_file: no PEM private key ({e})")))?;
        let builder = rustls::ServerConfig::builder_with_provider(provider())
            .with_safe_default_protocol_versions()
            .map_err(|e| ServeError::Config(format!("TLS: {e}")))?;
        let builder = match &self.client_ca {
            Some(pem) => {
                let mut roots = rustls::RootCertStore::empty();
                for c in certs("tls_client_ca_file", pem)? {
                    roots
                        .add(c)
                        .map_err(|e| ServeError::Config(format!("tls_client_ca_file: {e}")))?;
                }
                let verifier = rustls::server::WebPkiClientVerifier::builder_with_provider(
                    Arc::new(roots),
                    provider(),
                )
                .build()
                .map_err(|e| ServeError::Config(format!("tls_client_ca_file: {e}")))?;
                builder.with_client_cert_verifier(verifier)
            }
            None => builder.with_no_client_auth(),
        };
        let mut config = builder
            .with_single_cert(chain, key)
            .map_err(|e| ServeError::Config(format!("tls_cert_file/tls_key_file: {e}")))?;
        config.alpn_protocols = vec![b"h2".to_vec(), b"http/1.1".to_vec()];
        Ok(config)
    }

    /// The acceptor of the HTTP port.
    pub fn http(&self) -> Result<tokio_rustls::TlsAcceptor, ServeError> {
        Ok(tokio_rustls::TlsAcceptor::from(Arc::new(self.rustls()?)))
    }

    /// tonic's configuration of the gRPC port; handshakes are bounded by `timeout`.
    pub fn grpc(&self, timeout: std::time::Duration) -> tonic::transport::ServerTlsConfig {
        use tonic::transport::{Certificate, Identity, ServerTlsConfig};
        let mut c = ServerTlsConfig::new()
            .identity(Identity::from_pem(&self.cert, &self.key))
            .timeout(timeout);
        if let Some(ca) = &self.client_ca {
            c = c.client_ca_root(Certificate::from_pem(ca));
        }
        c
    }
}

/// Makes certificates for tests and for `driftless keys tls`: a CA, and leaf certificates
/// it signs for a server's names and for clients.
pub mod make {
    use rcgen::{
        BasicConstraints, CertificateParams, DnType, ExtendedKeyUsagePurpose, IsCa, Issuer,
        KeyPair, KeyUsagePurpose,
    };

    /// A certificate and its key, in PEM.
    #[derive(Debug, Clone)]
    pub struct Pem {
        /// The certificate.
        pub cert: String,
        /// Its private key (PKCS#8).
        pub key: String,
    }

    /// A certificate authority that signs leaves.
    pub struct Ca {
        issuer: Issuer<'static, KeyPair>,
        /// Its certificate (what clients and servers trust).
        pub cert: String,
    }

    impl Ca {
        /// A new self-signed CA named `name`.
        pub fn new(name: &str) -> Result<Ca, String> {
            let mut params =
                CertificateParams::new(Vec::<String>::new()).map_err(|e| e.to_string())?;
            params.distinguished_name.push(DnType::CommonName, name);
            params.is_ca = IsCa::Ca(BasicConstraints::Unconstrained);
            params.key_usages = vec![KeyUsagePurpose::KeyCertSign, KeyUsagePurpose::CrlSign];
            let key = KeyPair::generate().map_err(|e| e.to_string())?;
            let cert = params.self_signed(&key).map_err(|e| e.to_string())?;
            Ok(Ca {
                cert: cert.pem(),
                issuer: Issuer::new(params, key),
            })
        }

        /// A leaf for `names` (DNS names or IP addresses), for a server or a client.
        pub fn leaf(&self, names: &[&str], client: bool) -> Result<Pem, String> {
            let names: Vec<String> = names.iter().map(|s| s.to_string()).collect();
            let mut params = CertificateParams::new(names.clone()).map_err(|e| e.to_string())?;
            if let Some(n) = names.first() {
                params
                    .distinguished_name
                    .push(DnType::CommonName, n.as_str());
            }
            params.extended_key_usages = vec![if client {
                ExtendedKeyUsagePurpose::ClientAuth
            } else {
                ExtendedKeyUsagePurpose::ServerAuth
            }];
            let key = KeyPair::generate().map_err(|e| e.to_string())?;
            let cert = params
                .signed_by(&key, &self.issuer)
                .map_err(|e| e.to_string())?;
            Ok(Pem {
                cert: cert.pem(),
                key: key.serialize_pem(),
            })
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn made_certificates_load_and_bad_files_name_their_key() {
        let dir = tempfile::tempdir().expect("dir");
        let ca = make::Ca::new("driftless test CA").expect("ca");
        let leaf = ca.leaf(&["localhost", "127.0.0.1"], false).expect("leaf");
        let p = |n: &str| dir.path().join(n);
        std::fs::write(p("cert.pem"), &leaf.cert).expect("write");
        std::fs::write(p("key.pem"), &leaf.key).expect("write");
        std::fs::write(p("ca.pem"), &ca.cert).expect("write");
        std::fs::write(p("junk.pem"), "not pem").expect("write");
        let files =
            TlsFiles::load(&p("cert.pem"), &p("key.pem"), Some(&p("ca.pem"))).expect("loads");
        assert!(files.mutual());
        files.http().expect("acceptor");
        let e = TlsFiles::load(&p("junk.pem"), &p("key.pem"), None).expect_err("junk");
        assert!(e.to_string().contains("tls_cert_file"), "{e}");
        let e = TlsFiles::load(&p("cert.pem"), &p("cert.pem"), None).expect_err("no key");
        assert!(e.to_string().contains("tls_key_file"), "{e}");
        let other = ca.leaf(&["localhost"], false).expect("leaf");
        std::fs::write(p("other-key.pem"), &other.key).expect("write");
        let e = TlsFiles::load(&p("cert.pem"), &p("other-key.pem"), None).expect_err("mismatch");
        assert!(e.to_string().contains("tls_"), "{e}");
        let e = TlsFiles::load(&p("cert.pem"), &p("nope.pem"), None).expect_err("missing");
        assert!(e.to_string().contains("tls_key_file: cannot read"), "{e}");
    }
}
