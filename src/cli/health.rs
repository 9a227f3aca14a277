//! `driftless health`: asks a server's gRPC health service; exit 0 when it is SERVING
//! (the container's health check: the image has no curl or grpcurl).

use clap::Args;

/// Arguments of `driftless health`.
#[derive(Debug, Args)]
pub struct HealthArgs {
    /// The server's gRPC address; by default the one `driftless serve` would listen on
    /// here (`DRIFTLESS_GRPC_ADDR`, a wildcard host read as 127.0.0.1, else :50051).
    #[arg(long)]
    grpc: Option<String>,
    #[command(flatten)]
    client: super::client::ClientArgs,
    /// The service to ask about ("" for the server as a whole).
    #[arg(long, default_value = "driftless.v1.Localization")]
    service: String,
}

/// Checks and reports.
pub fn run(args: HealthArgs) -> anyhow::Result<()> {
    use tonic_health::pb::health_check_response::ServingStatus;
    use tonic_health::pb::{HealthCheckRequest, health_client::HealthClient};

    let url = args.grpc.clone().unwrap_or_else(|| {
        let addr =
            std::env::var("DRIFTLESS_GRPC_ADDR").unwrap_or_else(|_| "127.0.0.1:50051".into());
        format!(
            "http://{}",
            addr.replace("0.0.0.0", "127.0.0.1")
                .replace("[::]", "[::1]")
        )
    });
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()?;
    let status = rt.block_on(async {
        let channel = args.client.channel(&url).await?;
        let reply = HealthClient::new(channel)
            .check(HealthCheckRequest {
                service: args.service.clone(),
            })
            .await?;
        anyhow::Ok(reply.into_inner().status)
    })?;
    let name = ServingStatus::try_from(status).map_or("unknown", |s| s.as_str_name());
    println!("{url} {}: {name}", args.service);
    anyhow::ensure!(status == ServingStatus::Serving as i32, "not serving");
    Ok(())
}
