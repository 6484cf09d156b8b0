//! `worker`: one data-parallel replica of a monodist run (see `--help`).

mod deadlines;
mod device;
mod finite;
mod heartbeat;
mod held_out;
mod ring_join;
mod session;
mod trainer;
mod val_pictures;

use std::net::{SocketAddr, UdpSocket};
use std::path::PathBuf;
use std::process::ExitCode;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use allreduce::{Inbox, PeerService, Place, RingOptions, WireDtype};
use anyhow::{Context, Result};
use clap::Parser;
use config::{AllreduceDtype, BackendKind, TrainConfig};
use proto::auth::Token;
use proto::tls::{TlsArgs, TlsFiles};
use proto::{PROTOCOL_VERSION, Phase, Progress, RegisterReply, RegisterRequest};

use deadlines::Deadlines;
use ring_join::RingJoin;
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
    #[arg(long, default_value = "cpu", value_parser = model::backend::parse_compiled)]
    backend: BackendKind,
    /// Device index on that backend.
    #[arg(long, default_value_t = 0)]
    device: usize,
    #[command(flatten)]
    gpu: model::backend::GpuRuntimeOptions,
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
    /// Validation split file, when it lies elsewhere than on the coordinator's machine.
    #[arg(long)]
    val_split: Option<PathBuf>,
    /// Validation ground truth, when it lies elsewhere than on the coordinator's machine.
    #[arg(long)]
    val_gt: Option<PathBuf>,
    /// File holding the run's shared secret (else $MONODIST_TOKEN).
    #[arg(long)]
    token_file: Option<PathBuf>,
    #[command(flatten)]
    tls: TlsArgs,
    /// Name the certificates are checked against instead of the host dialled.
    #[arg(long, help_heading = "Security")]
    tls_domain: Option<String>,
    #[command(flatten)]
    deadlines: Deadlines,
}

fn main() -> ExitCode {
    allreduce::keep_freed_memory();
    proto::daemon::init_logging();
    proto::daemon::exit_code(run(Args::parse()))
}

fn run(args: Args) -> Result<()> {
    check_device(&args)?;
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()?;
    let token = Token::load(args.token_file.as_deref())?;
    let tls = args.tls.files(args.tls_domain.clone())?;
    // The Peer service is up before registering, so that its address is real.
    let (inbox, advertised) = runtime.block_on(serve_peer(&args, &token, tls.as_ref()))?;
    let (mut session, registration) =
        runtime.block_on(register(&args, &token, tls.as_ref(), advertised))?;
    let rank = registration.rank;
    let config = received_config(&registration.config_json, &args)?;
    let progress = Arc::new(Mutex::new(Progress {
        phase: Phase::Starting,
        epoch: registration.start_epoch,
        step: 0,
    }));
    let patience = args.deadlines.heartbeat_patience();
    let abort = runtime.block_on(async {
        heartbeat::start(session.clone(), rank, Arc::clone(&progress), patience)
    });
    let ring = RingJoin {
        place: place_in_ring(&registration),
        options: RingOptions {
            wire_dtype: wire_dtype(config.allreduce_dtype),
            ..args.deadlines.ring()
        },
        inbox,
        token,
        tls,
    };
    let stopped = abort.clone();
    let setup = Setup {
        runtime: &runtime,
        session: session.clone(),
        registration,
        config,
        ring,
        abort,
        progress,
    };
    let outcome = device::train_on(args.backend, args.device, setup);
    if stopped.check().is_ok() {
        tell_coordinator(&runtime, &mut session, rank, &outcome);
    }
    // Else the coordinator stopped the run, and knows, or it went silent, and cannot hear.
    outcome.map_err(|e| with_stop_reason(e, &stopped))
}

/// Applies the GPU runtime options and checks the device: a worker that cannot train must
/// not take a rank, as the others would wait for it.
fn check_device(args: &Args) -> Result<()> {
    if !args.gpu.apply()? && args.gpu.any() {
        tracing::warn!("the GPU runtime options are ignored: no GPU backend in this build");
    }
    if let (BackendKind::Cuda, Some(line)) = (args.backend, args.gpu.describe_convolutions()) {
        tracing::info!("{line}");
    }
    model::backend::check_device(args.backend, args.device)
        .with_context(|| format!("--backend {} --device {}", args.backend, args.device))
}

/// Connects to the coordinator and takes a rank, the Peer service reachable at `advertised`.
async fn register(
    args: &Args,
    token: &Token,
    tls: Option<&TlsFiles>,
    advertised: String,
) -> Result<(Session, RegisterReply)> {
    let mut session =
        Session::connect(&args.coordinator, token, tls, args.deadlines.calls()).await?;
    let registration = session
        .register(RegisterRequest {
            protocol_version: PROTOCOL_VERSION,
            peer_address: advertised.clone(),
            hostname: std::env::var("HOSTNAME").unwrap_or_else(|_| "worker".to_string()),
            backend: args.backend.to_string(),
            device: args.device as u32,
            pid: std::process::id(),
        })
        .await
        .context("registering with the coordinator")?;
    tracing::info!(
        "rank {} of {}, peer service at {advertised}",
        registration.rank,
        registration.world_size
    );
    Ok((session, registration))
}

/// The ring's format for the run's `--allreduce-dtype`.
fn wire_dtype(dtype: AllreduceDtype) -> WireDtype {
    match dtype {
        AllreduceDtype::F32 => WireDtype::F32,
        AllreduceDtype::Bf16 => WireDtype::Bf16,
        AllreduceDtype::F16 => WireDtype::F16,
    }
}

/// Where the coordinator placed this rank in the ring.
fn place_in_ring(registration: &RegisterReply) -> Place {
    Place {
        rank: registration.rank as usize,
        world: registration.world_size as usize,
        run: registration.run_id.clone(),
        next_address: registration.next_peer.clone(),
        prev_address: registration.prev_peer.clone(),
    }
}

/// `error`, and why the run was stopped where that is not already its cause: a rank whose
/// ring peer left because the coordinator went silent fails on the ring first, and should
/// still say what started it.
fn with_stop_reason(error: anyhow::Error, abort: &heartbeat::Abort) -> anyhow::Error {
    match abort.check() {
        Err(stopped) if !format!("{error:#}").contains(&stopped.to_string()) => {
            error.context(format!("{stopped} (and meanwhile this rank failed)"))
        }
        _ => error,
    }
}

/// Serves the ring's Peer service on --listen; returns its inbox and the address the other
/// workers dial.
async fn serve_peer(args: &Args, token: &Token, tls: Option<&TlsFiles>) -> Result<(Inbox, String)> {
    let incoming = proto::transport::listen(args.listen)?;
    let local = incoming.local_addr()?;
    let advertised = match &args.advertise {
        Some(a) => a.clone(),
        None => advertised_address(local, &args.coordinator)?,
    };
    let (peer_service, inbox) = PeerService::new();
    let server = proto::transport::server(tls)?.add_service(peer_service.into_server(token));
    tokio::spawn(server.serve_with_incoming(incoming));
    Ok((inbox, advertised))
}

/// The run's configuration as the coordinator sent it, with this machine's --data, --split,
/// --val-split and --val-gt where they lie elsewhere.
fn received_config(json: &str, args: &Args) -> Result<TrainConfig> {
    let mut config = TrainConfig::from_recorded_json(json)
        .context("the coordinator sent a configuration this worker cannot read")?;
    if let Some(data) = &args.data {
        config.data = data.clone();
    }
    if let Some(split) = &args.split {
        config.split = split.clone();
    }
    if args.val_split.is_some() {
        config.val_split = args.val_split.clone();
    }
    if args.val_gt.is_some() {
        config.val_gt = args.val_gt.clone();
    }
    Ok(config)
}

/// Tells the coordinator how this worker ended, best effort: it may already be gone.
fn tell_coordinator(
    runtime: &tokio::runtime::Runtime,
    session: &mut Session,
    rank: u32,
    outcome: &Result<()>,
) {
    let report = match outcome {
        Ok(()) => String::new(),
        Err(e) => format!("{e:#}"),
    };
    // Short: a hung coordinator must not hold up the exit.
    let said = runtime.block_on(session.shutdown(rank, report, Duration::from_secs(5)));
    if let Err(e) = said {
        tracing::warn!("could not tell the coordinator: {e:#}");
    }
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

#[cfg(test)]
mod tests {
    use super::*;

    fn args(extra: &[&str]) -> Args {
        let base = ["worker", "--coordinator", "http://127.0.0.1:50051"];
        Args::try_parse_from(base.iter().chain(extra)).unwrap()
    }

    #[test]
    fn the_advertised_address_is_the_route_to_the_coordinator() {
        let bound: SocketAddr = "10.1.2.3:6000".parse().unwrap();
        assert_eq!(
            advertised_address(bound, "http://x:1").unwrap(),
            "10.1.2.3:6000"
        );
        let any: SocketAddr = "0.0.0.0:6000".parse().unwrap();
        let local = advertised_address(any, "http://127.0.0.1:50051").unwrap();
        assert_eq!(local, "127.0.0.1:6000");
        let err = advertised_address(any, "not a url")
            .unwrap_err()
            .to_string();
        assert!(err.contains("invalid --coordinator URL"), "{err}");
    }

    #[test]
    fn every_deadline_has_a_default_and_refuses_zero() {
        let deadlines = args(&[]).deadlines;
        let calls = deadlines.calls();
        assert_eq!((calls.short.as_secs(), calls.wait.as_secs()), (30, 900));
        assert_eq!(deadlines.ring().read_timeout.as_secs(), 900);
        assert_eq!(deadlines.heartbeat_patience().as_secs(), 60);
        let set = args(&["--rpc-timeout", "5", "--ring-timeout", "7"]).deadlines;
        assert_eq!(set.calls().short.as_secs(), 5);
        assert_eq!(set.ring().read_timeout.as_secs(), 7);
        let base = ["worker", "--coordinator", "http://127.0.0.1:50051"];
        let zero = Args::try_parse_from(base.iter().chain(&["--heartbeat-patience", "0"]));
        assert!(
            zero.unwrap_err()
                .to_string()
                .contains("--heartbeat-patience")
        );
    }

    #[test]
    fn data_and_split_flags_override_the_coordinators_paths() {
        let sent = TrainConfig::baseline("/coord/data".into(), "/coord/split.txt".into());
        let json = serde_json::to_string(&sent).unwrap();
        let same = received_config(&json, &args(&[])).unwrap();
        assert_eq!(same.data, sent.data);
        let moved = received_config(&json, &args(&["--data", "/mnt/kitti", "--split", "s.txt"]));
        let moved = moved.unwrap();
        assert_eq!(
            (moved.data.to_str(), moved.split.to_str()),
            (Some("/mnt/kitti"), Some("s.txt"))
        );
        let err = received_config("not json", &args(&[])).unwrap_err();
        assert!(format!("{err:#}").contains("cannot read"), "{err:#}");
    }
}
