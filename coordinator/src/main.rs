//! `coordinator`: owns a data-parallel training run (see `--help`).

mod checkpoint;
mod cli;
mod config_file;
mod credentials;
mod demo;
mod local_workers;
mod mark;
mod presets;
mod recorder;
mod recovery;
mod run;
mod run_folder;
mod service;
mod state;
mod tally;
mod tensorboard;

use std::net::SocketAddr;
use std::process::ExitCode;
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::{Context, Result, bail};
use bytes::Bytes;
use config::TrainConfig;
use config::weights_folder::WeightsFolder;
use proto::auth::Token;
use proto::coordinator_server::CoordinatorServer;
use proto::tls::TlsFiles;
use tokio::signal::unix::{SignalKind, signal};
use tokio::sync::oneshot;
use tokio::task::JoinHandle;
use tonic::service::interceptor::InterceptedService;

use cli::Args;
use local_workers::{LocalWorkers, SpawnOptions};
use recorder::{Event, Metrics};
use run::{Run, Start};
use run_folder::{Record, RunFolder};
use service::CoordinatorService;
use state::Initial;

#[tokio::main]
async fn main() -> ExitCode {
    proto::daemon::init_logging();
    proto::daemon::exit_code(run(Args::parse_checked()).await)
}

/// Where a run begins: its configuration, its first epoch and, when resuming, the
/// checkpoint's blobs.
struct Beginning {
    config: TrainConfig,
    start: Start,
    initial: Option<Initial>,
}

async fn run(args: Args) -> Result<()> {
    if args.print_config {
        return print_config(&args);
    }
    let folder = RunFolder::new(&args.out);
    if !args.resume {
        folder.prepare_fresh(args.overwrite)?;
    }
    let before = folder.survey();
    let outcome = train(&args, &folder).await;
    if outcome.is_err()
        && let Err(e) = folder.undo_failed_start(&before)
    {
        tracing::warn!("cannot tidy --out after the failed start: {e:#}");
    }
    outcome
}

/// `--print-config`: the configuration the flags make, as TOML.
fn print_config(args: &Args) -> Result<()> {
    let placeholders = args.config.is_none() && args.data.is_none() && !args.spawn_local;
    if placeholders {
        println!(
            "# `data` and `split` are placeholders: set them here, or give --data and \
             --split beside --config."
        );
    }
    let config = match placeholders {
        true => args.placeholder_config()?,
        false => fresh_config(args)?,
    };
    print!("{}", config_file::to_toml(&config));
    Ok(())
}

/// The run: checked, served, recorded in `folder`, supervised to its end.
async fn train(args: &Args, folder: &RunFolder) -> Result<()> {
    let Beginning {
        config,
        start,
        initial,
    } = if args.resume {
        resumed(args)?
    } else {
        fresh(args)?
    };
    log_plan(&config, &start);
    let token = run_token(args)?;
    let tls = args.tls.files(None)?;

    // The port first: a start that cannot serve has written nothing.
    let (events, receiver) = tokio::sync::mpsc::unbounded_channel();
    let (epochs, workers) = (config.epochs, config.workers);
    let mut run = Run::new(config, start.clone(), args.out.clone(), events, initial);
    run.keep_last = args.keep_last;
    let run = Arc::new(run);
    let server = serve(&run, args, &token, tls.as_ref())?;
    std::fs::create_dir_all(folder.root())
        .with_context(|| format!("creating --out {}", folder.root().display()))?;
    let metrics = open_metrics(args, folder, &start, epochs, workers)?;
    let metrics = tokio::spawn(metrics.run(receiver));
    let mut workers = if args.spawn_local {
        Some(spawn_local(
            args,
            &folder.path(Record::Logs),
            run.world(),
            server.port,
            &token,
            tls.as_ref(),
        )?)
    } else {
        None
    };

    let outcome = supervise(&run, args, workers.as_mut()).await;
    if outcome.is_err() {
        // Let the workers hear of it through their heartbeats before the server goes.
        tokio::time::sleep(Duration::from_secs(3)).await;
    }
    server.stop().await;
    let last_checkpoint = run.last_checkpoint();
    let _ = run.events.send(Event::End);
    metrics.await.context("metrics task")??;
    if let (Ok(()), Some(workers)) = (&outcome, workers) {
        workers.wait()?;
    }
    outcome.map_err(|e| with_last_checkpoint(e, last_checkpoint))?;
    eprintln!(
        "done: checkpoints in {}, metrics in {}",
        folder.path(Record::Checkpoints).display(),
        folder.path(Record::Metrics).display()
    );
    Ok(())
}

/// The run's shared secret: the given one, or for local workers a new one when none is given.
fn run_token(args: &Args) -> Result<Token> {
    match (Token::load(args.token_file.as_deref()), args.spawn_local) {
        (Ok(token), _) => Ok(token),
        (Err(proto::auth::AuthError::Missing), true) => Ok(Token::generate()),
        (Err(e), _) => Err(e.into()),
    }
}

/// The run's metrics records in `folder`: `metrics.jsonl`, and TensorBoard's files unless
/// turned off.
fn open_metrics(
    args: &Args,
    folder: &RunFolder,
    start: &Start,
    epochs: usize,
    workers: usize,
) -> Result<Metrics> {
    let path = folder.path(Record::Metrics);
    let metrics = Metrics::open(&path, start, epochs)
        .with_context(|| format!("opening {}", path.display()))?
        .with_log_frequency(args.log_frequency);
    let Some(dir) = args.tensorboard_dir() else {
        return Ok(metrics);
    };
    let metrics = metrics
        .with_tensorboard(&dir, workers)
        .with_context(|| format!("creating TensorBoard files in {}", dir.display()))?;
    tracing::info!("TensorBoard: tensorboard --logdir {}", dir.display());
    Ok(metrics)
}

/// A stopped run's error, and where it can go on from.
fn with_last_checkpoint(error: anyhow::Error, last: Option<std::path::PathBuf>) -> anyhow::Error {
    match last {
        Some(dir) => anyhow::anyhow!(
            "{error:#}; the last good checkpoint is {}: `coordinator --resume --out OUT` \
             continues from it",
            dir.display()
        ),
        None => anyhow::anyhow!("{error:#}; no checkpoint was written"),
    }
}

/// A new run in an empty --out, on --data or the built-in demo dataset.
fn fresh(args: &Args) -> Result<Beginning> {
    prepare_checkpoints(args)?;
    Ok(Beginning {
        config: fresh_config(args)?,
        start: Start::fresh(),
        initial: None,
    })
}

/// Removes what an interrupted checkpoint write left.
fn prepare_checkpoints(args: &Args) -> Result<()> {
    let removed = checkpoint::remove_leftovers(&args.out)
        .context("removing leftover temporary checkpoint folders")?;
    for dir in removed {
        tracing::info!(
            "removed {}, left by an interrupted checkpoint write",
            dir.display()
        );
    }
    Ok(())
}

/// A fresh run's configuration: --config's, or --method's and --preset's on --data or the
/// built-in demo dataset, with the flags over it.
fn fresh_config(args: &Args) -> Result<TrainConfig> {
    if let Some(file) = &args.config {
        return args.file_config(file);
    }
    let (data, demo) = match (&args.data, args.spawn_local) {
        (Some(data), _) => (data.clone(), false),
        (None, true) => (demo::dataset()?, true),
        (None, false) => {
            bail!("--data is required (or --config FILE, or --spawn-local for the built-in demo)")
        }
    };
    args.train_config(&data, demo)
}

/// The run in --out, continued after its newest checkpoint that verifies.
fn resumed(args: &Args) -> Result<Beginning> {
    prepare_checkpoints(args)?;
    let checkpoint::Found {
        checkpoint: found,
        skipped,
    } = checkpoint::latest(&args.out).context("resuming from --out")?;
    for skip in &skipped {
        tracing::warn!("skipped {}: {}", skip.dir.display(), skip.reason);
    }
    let recorded_shape = (found.config.workers, found.config.steps_per_epoch);
    let config = args.resume_config(found.config)?;
    let start = Start {
        at: found.recorded.point(),
        resume: true,
    };
    if start.at.epoch >= config.epochs {
        bail!(
            "{} completed epoch {} of {}: nothing left to train (raise --epochs)",
            found.dir.display(),
            start.at.epoch,
            config.epochs
        );
    }
    if start.at.step > 0 && (config.workers, config.steps_per_epoch) != recorded_shape {
        bail!(
            "{} is a checkpoint inside epoch {}: its epoch goes on only with the same \
             --workers and --steps (resume from an epoch's checkpoint to change them)",
            found.dir.display(),
            start.at.epoch + 1
        );
    }
    tracing::info!(
        "resuming {} at step {} of epoch {} (step {} of the run)",
        found.dir.display(),
        start.at.step + 1,
        start.at.epoch + 1,
        start.at.global_step
    );
    let initial = Some(Initial {
        weights: Bytes::from(found.weights),
        optimizer: Bytes::from(found.optimizer),
        teacher: found.teacher.map(Bytes::from),
        step: start.at.step,
    });
    Ok(Beginning {
        config,
        start,
        initial,
    })
}

fn log_plan(config: &TrainConfig, start: &Start) {
    tracing::info!(
        "{} workers x {} micro-batches x batch {} at {}x{}, epochs {}..{} of {}{}",
        config.workers,
        config.grad_accum,
        config.batch_size,
        config.width,
        config.height,
        start.at.epoch + 1,
        config.epochs,
        config.epochs,
        config
            .steps_per_epoch
            .map_or(String::new(), |s| format!(", at most {s} steps each"))
    );
    if let Some(dir) = config.load_weights.as_deref().filter(|_| !start.resume) {
        log_load_weights(dir);
    }
    if config.pretrained.is_some() && config.pose_pretrained_file().is_none() {
        tracing::warn!(
            "--pretrained builds the depth encoder only: the pose network's ResNet{} starts from \
             random weights (--pose-pretrained takes torchvision's file, {})",
            config.model.pose_layers,
            config::pretrained_urls::TORCHVISION_RESNET18_URL
        );
    }
}

/// Where a fine-tuned run's weights come from, and that an optimizer state beside them is
/// not what it starts from.
fn log_load_weights(dir: &std::path::Path) {
    tracing::info!("every network starts from the weights in {}", dir.display());
    let unused = WeightsFolder::open(dir)
        .ok()
        .and_then(|f| f.unused_optimizer());
    if let Some(optimizer) = unused {
        tracing::info!(
            "{} is not used: the optimizer starts afresh, as Monodepth2's \
             --load_weights_folder without adam.pth",
            optimizer.display()
        );
    }
}

/// The Coordinator service, serving until stopped.
struct Server {
    port: u16,
    stop: oneshot::Sender<()>,
    task: JoinHandle<Result<(), tonic::transport::Error>>,
}

impl Server {
    /// Stops serving: open calls get a few seconds to end, then the server goes with them. A
    /// stopped peer's connection would end only by keepalive, and its handlers hold the run.
    async fn stop(mut self) {
        let _ = self.stop.send(());
        if tokio::time::timeout(Duration::from_secs(5), &mut self.task)
            .await
            .is_err()
        {
            self.task.abort();
            let _ = self.task.await;
        }
    }
}

/// Binds --listen (an ephemeral loopback port for a local run left at the default) and
/// serves the run there.
fn serve(run: &Arc<Run>, args: &Args, token: &Token, tls: Option<&TlsFiles>) -> Result<Server> {
    let listen = if args.spawn_local && args.listen == default_listen() {
        SocketAddr::from(([127, 0, 0, 1], 0))
    } else {
        args.listen
    };
    let incoming = proto::transport::listen(listen)?;
    let address = incoming.local_addr()?;
    let service = CoordinatorServer::new(CoordinatorService::new(Arc::clone(run)))
        .max_decoding_message_size(proto::MAX_MESSAGE_BYTES)
        .max_encoding_message_size(proto::MAX_MESSAGE_BYTES);
    let router =
        proto::transport::server(tls)?.add_service(InterceptedService::new(service, token.check()));
    let (stop, stopped) = oneshot::channel::<()>();
    let task = tokio::spawn(router.serve_with_incoming_shutdown(incoming, async {
        let _ = stopped.await;
    }));
    let url = format!("{}://{address}", proto::tls::scheme(tls));
    tracing::info!(
        "serving on {url}; waiting for {} workers (worker --coordinator {url})",
        run.world()
    );
    Ok(Server {
        port: address.port(),
        stop,
        task,
    })
}

/// --spawn-local: the run's workers as processes on this machine, logging under `logs`.
fn spawn_local(
    args: &Args,
    logs: &std::path::Path,
    count: usize,
    port: u16,
    token: &Token,
    tls: Option<&TlsFiles>,
) -> Result<LocalWorkers> {
    let bin = match &args.worker_bin {
        Some(bin) => bin.clone(),
        None => local_workers::default_worker_bin()?,
    };
    let coordinator = format!("{}://127.0.0.1:{port}", proto::tls::scheme(tls));
    let tls_flags = tls.map_or(Vec::new(), TlsFiles::flags);
    LocalWorkers::spawn(SpawnOptions {
        count,
        bin: &bin,
        coordinator: &coordinator,
        token,
        backend: &args.backend,
        devices: &args.gpus,
        tls: tls_flags,
        logs,
    })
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
    // A scheduler's stop (Slurm, Kubernetes, `kill`) is SIGTERM: stop as cleanly as on Ctrl-C.
    let mut terminate = signal(SignalKind::terminate()).context("listening for SIGTERM")?;
    let finished = run.finished();
    tokio::pin!(finished);
    loop {
        tokio::select! {
            result = &mut finished => return result.map_err(anyhow::Error::msg),
            _ = tokio::signal::ctrl_c() => run.stop("interrupted (SIGINT)"),
            _ = terminate.recv() => run.stop("terminated (SIGTERM)"),
            _ = tick.tick() => {
                let registered = run.registered();
                if registered < run.world() && started.elapsed() > register_timeout {
                    run.stop(format!(
                        "only {registered} of {} workers registered within {} s; start the rest with `worker --coordinator URL`",
                        run.world(),
                        register_timeout.as_secs()
                    ));
                }
                for pid in run.lose_silent(heartbeat_timeout) {
                    // A hung local worker is killed and started again; a remote one is
                    // replaced by whoever registers.
                    if let Some(workers) = workers.as_mut()
                        && let Some(index) = workers.index_of(pid)
                    {
                        workers.respawn(index)?;
                    }
                }
                if let Some(silent) = run.silent_workers(heartbeat_timeout) {
                    run.stop(silent);
                }
                if let Some(workers) = workers.as_mut() {
                    workers.name_logs_by_rank(|pid| run.read(|state| state.rank_of_pid(pid)));
                }
                if let Some(workers) = workers.as_mut()
                    && let Some(failure) = workers.failure()
                    && run.lose_process(failure.pid, &failure.message)
                {
                    workers.respawn(failure.index)?;
                }
            }
        }
    }
}
