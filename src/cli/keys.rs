//! `driftless keys` and `driftless token`: the files a server with TLS and tokens needs,
//! made here (for a test bench, a staging fleet, or to see the formats), and tokens
//! signed with them. A production fleet's CA and token issuer are its own; the server
//! only reads PEM files and a JWKS.

use std::path::{Path, PathBuf};

use anyhow::Context;
use clap::{Args, Subcommand};

use driftless::server::auth::issue;
use driftless::server::tls::make::Ca;

/// What `driftless keys` makes.
#[derive(Debug, Subcommand)]
pub enum KeysCommand {
    /// A CA, a server certificate it signs for `--name`s (`ca.pem`, `server.pem`,
    /// `server-key.pem`), and client certificates for mTLS (`--client NAME`:
    /// `NAME.pem`, `NAME-key.pem`).
    Tls(TlsArgs),
    /// An Ed25519 token-signing key (`token-signing.pem`, keep it with the issuer) and
    /// the JWKS of its public half for the server (`jwks.json`).
    Token(TokenKeyArgs),
}

/// Arguments of `driftless keys tls`.
#[derive(Debug, Args)]
pub struct TlsArgs {
    /// Folder to write into (made if missing).
    #[arg(long)]
    out: PathBuf,
    /// DNS names and IP addresses of the server (repeatable).
    #[arg(long = "name", default_values = ["localhost", "127.0.0.1"])]
    names: Vec<String>,
    /// A client certificate of this name (repeatable).
    #[arg(long = "client")]
    clients: Vec<String>,
}

/// Arguments of `driftless keys token`.
#[derive(Debug, Args)]
pub struct TokenKeyArgs {
    /// Folder to write into (made if missing).
    #[arg(long)]
    out: PathBuf,
    /// The key id (`kid`) of the key.
    #[arg(long, default_value = "driftless-1")]
    kid: String,
}

/// Arguments of `driftless token`.
#[derive(Debug, Args)]
pub struct TokenArgs {
    /// The Ed25519 signing key (PKCS#8 PEM, `driftless keys token`).
    #[arg(long)]
    key: PathBuf,
    /// The subject: the vehicle id (or an operator's name with `--operator`).
    #[arg(long)]
    subject: String,
    /// With the operator scope: every vehicle's sessions.
    #[arg(long)]
    operator: bool,
    /// Lifetime in seconds.
    #[arg(long, default_value_t = 3600)]
    ttl_s: i64,
    /// The key id to name (the JWKS's `kid`).
    #[arg(long)]
    kid: Option<String>,
    /// `iss` claim (the server's `jwt_issuer`).
    #[arg(long)]
    issuer: Option<String>,
    /// `aud` claim (the server's `jwt_audience`).
    #[arg(long)]
    audience: Option<String>,
}

/// Writes `text` to `dir/name`; a secret is the owner's alone before a byte of it is
/// written (a file made with the default mode and narrowed after could be read in
/// between, and opened by another process that then keeps reading).
fn write(dir: &Path, name: &str, text: &str, secret: bool) -> anyhow::Result<()> {
    use std::io::Write;
    let path = dir.join(name);
    let context = || format!("writing {}", path.display());
    let mut options = std::fs::OpenOptions::new();
    options.write(true).create(true).truncate(true);
    #[cfg(unix)]
    if secret {
        use std::os::unix::fs::OpenOptionsExt;
        options.mode(0o600);
    }
    let mut file = options.open(&path).with_context(context)?;
    // a file that was there keeps its mode through the open: narrowed before the write
    #[cfg(unix)]
    if secret {
        use std::os::unix::fs::PermissionsExt;
        file.set_permissions(std::fs::Permissions::from_mode(0o600))
            .with_context(context)?;
    }
    let _ = secret;
    file.write_all(text.as_bytes()).with_context(context)?;
    println!("{}", path.display());
    Ok(())
}

/// Runs `driftless keys`.
pub fn run(command: KeysCommand) -> anyhow::Result<()> {
    let err = |e: String| anyhow::anyhow!(e);
    match command {
        KeysCommand::Tls(a) => {
            std::fs::create_dir_all(&a.out)?;
            let ca = Ca::new("driftless CA").map_err(err)?;
            let names: Vec<&str> = a.names.iter().map(String::as_str).collect();
            let server = ca.leaf(&names, false).map_err(err)?;
            write(&a.out, "ca.pem", &ca.cert, false)?;
            write(&a.out, "server.pem", &server.cert, false)?;
            write(&a.out, "server-key.pem", &server.key, true)?;
            for c in &a.clients {
                anyhow::ensure!(
                    !c.is_empty()
                        && c.chars()
                            .all(|ch| ch.is_ascii_alphanumeric() || "-_.".contains(ch)),
                    "--client {c:?}: letters, digits, '-', '_' and '.' only (it names files)"
                );
                let leaf = ca.leaf(&[c.as_str()], true).map_err(err)?;
                write(&a.out, &format!("{c}.pem"), &leaf.cert, false)?;
                write(&a.out, &format!("{c}-key.pem"), &leaf.key, true)?;
            }
            Ok(())
        }
        KeysCommand::Token(a) => {
            std::fs::create_dir_all(&a.out)?;
            let (pem, jwks) = issue::ed25519_keypair(&a.kid).map_err(err)?;
            write(&a.out, "token-signing.pem", &pem, true)?;
            write(&a.out, "jwks.json", &jwks, false)?;
            Ok(())
        }
    }
}

/// Runs `driftless token`: prints a signed token.
pub fn token(a: TokenArgs) -> anyhow::Result<()> {
    let pem =
        std::fs::read_to_string(&a.key).with_context(|| format!("--key {}", a.key.display()))?;
    let spec = issue::TokenSpec {
        subject: &a.subject,
        ttl_s: a.ttl_s,
        operator: a.operator,
        kid: a.kid.as_deref(),
        issuer: a.issuer.as_deref(),
        audience: a.audience.as_deref(),
    };
    println!(
        "{}",
        issue::token(&pem, &spec).map_err(|e| anyhow::anyhow!(e))?
    );
    Ok(())
}
