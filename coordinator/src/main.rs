//! `coordinator`: owns a data-parallel training run (see `--help`).

mod checkpoint;
mod cli;
mod demo;
mod local;
mod metrics;
mod presets;
mod service;
mod state;

use std::io::IsTerminal;
use std::net::SocketAddr;
use std::process::ExitCode;
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::{Context, Result, bail};
use bytes::Bytes;
use clap::Parser;
use proto::auth::Token;
use proto::coordinator_server::CoordinatorServer;
use proto::tls::TlsFiles;
use tonic::service::interceptor::InterceptedService;
use tonic::transport::server::TcpIncoming;
use tracing_subscriber::EnvFilter;

use cli::Args;
use local::{LocalWorkers, SpawnOptions};
use metrics::Metrics;
use service::CoordinatorService;
use state::{Run, Start};

#[tokio::main]
async fn main() -> ExitCode {
    tracing_subscriber::fmt()
        .with_env_filter(
            EnvFilter::try_from_default_env().unwrap_or_else(|_| EnvFilter::new("info")),
        )
        .with_writer(std::io::stderr)
        .with_ansi(std::io::stderr().is_terminal())
        .init();
    match run(Args::parse()).await {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::FAILURE
        }
    }
}

async fn run(args: Args) -> Result<()> {
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("creating --out {}", args.out.display()))?;
    let (config, start, initial) = if args.resume {
        let found = checkpoint::latest(&args.out)?;
        let config = args.resume_config(found.config)?;
        let start = Start {
            epoch: found.position.epoch + 1,
            global_step: found.position.global_step,
            resume: true,
        };
        if start.epoch >= config.epochs {
            bail!(
                "{} completed epoch {} of {}: nothing left to train (raise --epochs)",
                found.dir.display(),
                start.epoch,
                config.epochs
            );
        }
        tracing::info!(
            "resuming {} at epoch {} (step {})",
            found.dir.display(),
            start.epoch + 1,
            start.global_step
        );
        let blobs = (Bytes::from(found.weights), Bytes::from(found.optimizer));
        (config, start, Some(blobs))
    } else {
        checkpoint::ensure_fresh(&args.out)?;
        let (data, demo) = match (&args.data, args.spawn_local) {
            (Some(data), _) => (data.clone(), false),
            (None, true) => (demo::dataset()?, true),
            (None, false) => bail!("--data is required (or --spawn-local for the built-in demo)"),
        };
        let config = args.train_config(&data, demo)?;
        let start = Start {
            epoch: 0,
            global_step: 0,
            resume: false,
        };
        (config, start, None)
    };
    tracing::info!(
        "{} workers x {} micro-batches x batch {} at {}x{}, epochs {}..{} of {}{}",
        config.workers,
        config.grad_accum,
        config.batch_size,
        config.width,
        config.height,
        start.epoch + 1,
        config.epochs,
        config.epochs,
        config
            .steps_per_epoch
            .map_or(String::new(), |s| format!(", at most {s} steps each"))
    );

    let token = match (Token::load(args.token_file.as_deref()), args.spawn_local) {
        (Ok(token), _) => token,
        (Err(proto::auth::AuthError::Missing), true) => Token::generate(),
        (Err(e), _) => return Err(e.into()),
    };
    let tls = TlsFiles::from_options(
        args.tls_cert.clone(),
        args.tls_key.clone(),
        args.tls_ca.clone(),
        None,
    )?;
    let listen = if args.spawn_local && args.listen == default_listen() {
        SocketAddr::from(([127, 0, 0, 1], 0))
    } else {
        args.listen
    };
    let incoming = TcpIncoming::bind(listen)
        .map_err(|e| anyhow::anyhow!("cannot listen on {listen}: {e}"))?
        .with_nodelay(Some(true));
    let address = incoming.local_addr()?;

    let (events, receiver) = tokio::sync::mpsc::unbounded_channel();
    let metrics_path = args.out.join("metrics.jsonl");
    let metrics = Metrics::open(&metrics_path, start.epoch, config.epochs)
        .with_context(|| format!("opening {}", metrics_path.display()))?;
    let metrics = tokio::spawn(metrics.run(receiver));

    let world = config.workers;
    let run = Arc::new(Run::new(config, start, args.out.clone(), events, initial));
    let service = CoordinatorServer::new(CoordinatorService::new(Arc::clone(&run)))
        .max_decoding_message_size(proto::MAX_MESSAGE_BYTES)
        .max_encoding_message_size(proto::MAX_MESSAGE_BYTES);
    let server = proto::transport::server(tls.as_ref())?
        .add_service(InterceptedService::new(service, token.check()));
    let (stop_server, stopped) = tokio::sync::oneshot::channel::<()>();
    let server = tokio::spawn(server.serve_with_incoming_shutdown(incoming, async {
        let _ = stopped.await;
    }));
    let url = format!("{}://{address}", proto::tls::scheme(tls.as_ref()));
    tracing::info!("serving on {url}; waiting for {world} workers (worker --coordinator {url})");

    let mut workers = if args.spawn_local {
        let bin = match &args.worker_bin {
            Some(bin) => bin.clone(),
            None => local::default_worker_bin()?,
        };
        let local_url = format!(
            "{}://127.0.0.1:{}",
            proto::tls::scheme(tls.as_ref()),
            address.port()
        );
        let tls_flags = tls.as_ref().map_or(Vec::new(), |t| {
            vec![
                ("--tls-cert", t.cert.clone()),
                ("--tls-key", t.key.clone()),
                ("--tls-ca", t.ca.clone()),
            ]
        });
        Some(LocalWorkers::spawn(SpawnOptions {
            count: world,
            bin: &bin,
            coordinator: &local_url,
            token: &token,
            backend: &args.backend,
            tls: tls_flags,
            logs: &args.out.join("logs"),
        })?)
    } else {
        None
    };

    let outcome = supervise(&run, &args, workers.as_mut()).await;
    if outcome.is_err() {
        // Let the workers hear of it through their heartbeats before the server goes.
        tokio::time::sleep(Duration::from_secs(3)).await;
    }
    let _ = stop_server.send(());
    let _ = server.await;
    drop(run);
    metrics.await.context("metrics task")??;
    if let (Ok(()), Some(workers)) = (&outcome, workers) {
        workers.wait()?;
    }
    outcome?;
    eprintln!(
        "done: checkpoints in {}, metrics in {}",
        checkpoint::checkpoints_dir(&args.out).display(),
        metrics_path.display()
    );
    Ok(())
}

fn default_listen() -> SocketAddr {
    "0.0.0.0:50051".parse().expect("valid address")
}

/// Waits for the run to finish, stopping it on a missing or silent worker or Ctrl-C.
async fn supervise(run: &Run, args: &Args, mut workers: Option<&mut LocalWorkers>) -> Result<()> {
    let started = Instant::now();
    let register_timeout = Duration::from_secs(args.register_timeout);
    let heartbeat_timeout = Duration::from_secs(args.heartbeat_timeout);
    let mut tick = tokio::time::interval(Duration::from_secs(1));
    let finished = run.finished();
    tokio::pin!(finished);
    loop {
        tokio::select! {
            result = &mut finished => return result.map_err(anyhow::Error::msg),
            _ = tokio::signal::ctrl_c() => run.abort("interrupted"),
            _ = tick.tick() => {
                let registered = run.registered();
                if registered < run.world() && started.elapsed() > register_timeout {
                    run.abort(format!(
                        "only {registered} of {} workers registered within {} s; start the rest with `worker --coordinator URL`",
                        run.world(),
                        register_timeout.as_secs()
                    ));
                }
                if let Some(silent) = run.silent_workers(heartbeat_timeout) {
                    run.abort(silent);
                }
                if let Some(failure) = workers.as_mut().and_then(|w| w.failure()) {
                    run.abort(failure);
                }
            }
        }
    }
}
