//! `worker`: one data-parallel replica of a monodist run (see `--help`).

mod device;
mod heartbeat;
mod session;
mod trainer;

use std::io::IsTerminal;
use std::net::{SocketAddr, UdpSocket};
use std::path::PathBuf;
use std::process::ExitCode;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use allreduce::{PeerService, Ring, RingOptions};
use anyhow::{Context, Result};
use clap::Parser;
use model::backend::BackendKind;
use model::config::TrainConfig;
use proto::auth::Token;
use proto::tls::TlsFiles;
use proto::{PROTOCOL_VERSION, Phase, RegisterRequest};
use tonic::transport::server::TcpIncoming;
use tracing_subscriber::EnvFilter;

use heartbeat::Position;
use session::Session;
use trainer::Setup;

/// Trains one replica of a data-parallel monodist run.
///
/// Registers with the coordinator, receives its rank, the configuration and the initial
/// weights, trains on its share of every epoch, and averages gradients with the other workers
/// over a ring of direct worker-to-worker streams (served on --listen).
#[derive(Debug, Parser)]
#[command(version, max_term_width = 100)]
struct Args {
    /// Coordinator URL, e.g. http://10.0.0.1:50051 (https:// with TLS).
    #[arg(long, env = "MONODIST_COORDINATOR")]
    coordinator: String,
    /// Tensor backend.
    #[arg(long, default_value = "cpu")]
    backend: BackendKind,
    /// Device index on that backend.
    #[arg(long, default_value_t = 0)]
    device: usize,
    /// Folder for compiled GPU kernels and autotune results: later runs (and every worker
    /// sharing the folder) skip compilation and tuning.
    #[arg(long, env = "MONODIST_KERNEL_CACHE")]
    kernel_cache: Option<PathBuf>,
    /// Where to serve the ring's Peer service.
    #[arg(long, default_value = "0.0.0.0:50052")]
    listen: SocketAddr,
    /// host:port the other workers dial for --listen (default: this machine's address on the
    /// route to the coordinator, and the listening port).
    #[arg(long, env = "MONODIST_ADVERTISE")]
    advertise: Option<String>,
    /// Dataset root, when it is mounted elsewhere than on the coordinator's machine.
    #[arg(long)]
    data: Option<PathBuf>,
    /// Training split file, when it lies elsewhere than on the coordinator's machine.
    #[arg(long)]
    split: Option<PathBuf>,
    /// File holding the run's shared secret (else $MONODIST_TOKEN).
    #[arg(long)]
    token_file: Option<PathBuf>,
    /// PEM certificate of this worker's Peer service (TLS needs all three --tls-* files).
    #[arg(long)]
    tls_cert: Option<PathBuf>,
    #[arg(long)]
    tls_key: Option<PathBuf>,
    /// PEM CA certificate that signed the coordinator's and every worker's certificate.
    #[arg(long)]
    tls_ca: Option<PathBuf>,
    /// Name the certificates are checked against instead of the host dialled.
    #[arg(long)]
    tls_domain: Option<String>,
}

fn main() -> ExitCode {
    allreduce::keep_freed_memory();
    tracing_subscriber::fmt()
        .with_env_filter(
            EnvFilter::try_from_default_env().unwrap_or_else(|_| EnvFilter::new("info")),
        )
        .with_writer(std::io::stderr)
        .with_ansi(std::io::stderr().is_terminal())
        .init();
    match run(Args::parse()) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::FAILURE
        }
    }
}

fn run(args: Args) -> Result<()> {
    let gpu_runtime = model::backend::GpuRuntimeOptions {
        kernel_cache: args.kernel_cache.clone(),
        ..Default::default()
    };
    if gpu_runtime.any() && !gpu_runtime.apply() {
        tracing::warn!("--kernel-cache ignored: no GPU backend in this build");
    }
    // A worker that cannot train must not take a rank: the others would wait for it.
    model::backend::check_device(args.backend, args.device)
        .with_context(|| format!("--backend {} --device {}", args.backend, args.device))?;
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()?;
    let token = Token::load(args.token_file.as_deref())?;
    let tls = TlsFiles::from_options(
        args.tls_cert.clone(),
        args.tls_key.clone(),
        args.tls_ca.clone(),
        args.tls_domain.clone(),
    )?;

    // The Peer service is up before registering, so that its address is real.
    let (peer_service, inbox) = PeerService::new();
    let (incoming, advertised) = runtime.block_on(async {
        let incoming = TcpIncoming::bind(args.listen)
            .map_err(|e| anyhow::anyhow!("cannot listen on {}: {e}", args.listen))?
            .with_nodelay(Some(true));
        let local = incoming.local_addr()?;
        let advertised = match &args.advertise {
            Some(a) => a.clone(),
            None => advertised_address(local, &args.coordinator)?,
        };
        anyhow::Ok((incoming, advertised))
    })?;
    let server =
        proto::transport::server(tls.as_ref())?.add_service(peer_service.into_server(&token));
    runtime.spawn(server.serve_with_incoming(incoming));

    let mut session =
        runtime.block_on(Session::connect(&args.coordinator, &token, tls.as_ref()))?;
    let hostname = std::env::var("HOSTNAME").unwrap_or_else(|_| "worker".to_string());
    let registration = runtime
        .block_on(session.register(RegisterRequest {
            protocol_version: PROTOCOL_VERSION,
            peer_address: advertised.clone(),
            hostname,
            backend: args.backend.to_string(),
            device: args.device as u32,
        }))
        .context("registering with the coordinator")?;
    let rank = registration.rank;
    tracing::info!(
        "rank {rank} of {}, peer service at {advertised}",
        registration.world_size
    );
    let mut config = TrainConfig::from_recorded_json(&registration.config_json)
        .context("the coordinator sent a configuration this worker cannot read")?;
    if let Some(data) = args.data {
        config.data = data;
    }
    if let Some(split) = args.split {
        config.split = split;
    }

    let position = Arc::new(Mutex::new(Position {
        phase: Phase::Starting,
        epoch: registration.start_epoch,
        step: 0,
    }));
    let abort =
        runtime.block_on(async { heartbeat::start(session.clone(), rank, Arc::clone(&position)) });
    let (world, run_id, next) = (
        registration.world_size as usize,
        registration.run_id.clone(),
        registration.next_peer.clone(),
    );
    let runtime_ref = &runtime;
    let ring_abort = abort.clone();
    let connect_ring = Box::new(move || -> Result<Ring> {
        let ring = runtime_ref.block_on(ring_abort.guard(async {
            Ok(Ring::connect(
                rank as usize,
                world,
                &run_id,
                &next,
                inbox,
                &token,
                tls.as_ref(),
                &RingOptions::default(),
            )
            .await?)
        }));
        ring.context("connecting the all-reduce ring")
    });
    let setup = Setup {
        runtime: &runtime,
        session: session.clone(),
        registration,
        config,
        connect_ring,
        abort,
        position,
    };
    let outcome = device::train_on(args.backend, args.device, setup);
    let report = match &outcome {
        Ok(()) => String::new(),
        Err(e) => format!("{e:#}"),
    };
    // Best effort: the coordinator may already be gone.
    let said = runtime.block_on(async {
        tokio::time::timeout(Duration::from_secs(5), session.shutdown(rank, report)).await
    });
    if let Ok(Err(e)) = said {
        tracing::warn!("could not tell the coordinator: {e:#}");
    }
    outcome
}

/// `local`'s port at the address this machine uses to reach the coordinator.
fn advertised_address(local: SocketAddr, coordinator: &str) -> Result<String> {
    if !local.ip().is_unspecified() {
        return Ok(local.to_string());
    }
    let uri: tonic::transport::Uri = coordinator
        .parse()
        .with_context(|| format!("invalid --coordinator URL `{coordinator}`"))?;
    let host = uri.host().context("--coordinator has no host")?;
    let port = uri.port_u16().unwrap_or(50051);
    // Connecting a UDP socket sends nothing; it only picks the route and so the source address.
    let probe = UdpSocket::bind(("0.0.0.0", 0))?;
    probe
        .connect((host.trim_matches(|c| c == '[' || c == ']'), port))
        .with_context(|| {
            format!("finding the route to {coordinator} (pass --advertise HOST:PORT)")
        })?;
    Ok(SocketAddr::new(probe.local_addr()?.ip(), local.port()).to_string())
}
