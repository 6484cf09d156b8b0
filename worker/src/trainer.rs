//! The training loop of one replica: its share of every epoch, gradients averaged over the
//! ring each step, and the epoch-end handshake (BatchNorm averaging, weight hash,
//! checkpoint upload, teacher download).

use std::sync::{Arc, Mutex};
use std::time::Instant;

use allreduce::Ring;
use anyhow::{Context, Result, anyhow, bail, ensure};
use burn::tensor::backend::AutodiffBackend;
use model::config::TrainConfig;
use model::data::loader::{Batch, DatasetOptions, EpochLoader, LoaderConfig, TripletDataset};
use model::train::{LossTerms, Replica, to_host};
use proto::{BlobId, BlobKind, EpochEndRequest, Phase, ReadyRequest, RegisterReply, StepReport};
use tokio::runtime::Runtime;

use crate::heartbeat::{Abort, Position};
use crate::session::Session;

/// Everything a replica needs besides its backend.
pub struct Setup<'a> {
    pub runtime: &'a Runtime,
    pub session: Session,
    pub registration: RegisterReply,
    pub config: TrainConfig,
    /// Connects the ring once every worker is ready.
    pub connect_ring: Box<dyn FnOnce() -> Result<Ring> + 'a>,
    pub abort: Abort,
    pub position: Arc<Mutex<Position>>,
}

pub fn train<B: AutodiffBackend>(device: B::Device, setup: Setup) -> Result<()> {
    let Setup {
        runtime,
        mut session,
        registration: reg,
        config,
        connect_ring,
        abort,
        position,
    } = setup;
    let rank = reg.rank as usize;
    let world = reg.world_size as usize;
    let block = Blocker {
        runtime,
        abort: &abort,
    };

    let options = DatasetOptions {
        skip_missing: config.skip_missing,
        skip_bad: config.skip_bad,
        ..DatasetOptions::default()
    };
    let dataset = TripletDataset::open(&config.data, &config.split, options)
        .with_context(|| format!("opening the split {}", config.split.display()))?;
    if dataset.skipped_missing + dataset.skipped_bad_calib > 0 {
        tracing::warn!(
            "skipped {} split lines with missing frames and {} with bad calibration",
            dataset.skipped_missing,
            dataset.skipped_bad_calib
        );
    }
    let dataset = Arc::new(dataset);
    let mut replica = Replica::<B>::new(&config, &device).context("building the networks")?;
    if reg.upload_initial_weights {
        let id = blob(BlobKind::InitialWeights, 0);
        block.on(session.put_blob(id, replica.state_bytes()))?;
    }
    let num_bn_stats = replica.running_stats_host().len();
    let ready = block.on(session.ready(ReadyRequest {
        rank: rank as u32,
        num_samples: dataset.len() as u64,
        num_parameters: replica.num_params() as u64,
        num_bn_stats: num_bn_stats as u64,
    }))?;
    let steps = ready.steps_per_epoch as usize;
    let initial = block.on(session.get_blob(blob(BlobKind::InitialWeights, 0)))?;
    replica
        .load_state_bytes(&initial)
        .context("loading the initial weights")?;
    if reg.resume {
        let optimizer = block.on(session.get_blob(blob(BlobKind::InitialOptimizer, 0)))?;
        replica
            .load_optimizer_bytes(&optimizer)
            .context("loading the optimizer state")?;
        if config.distillation_weight(reg.start_epoch as usize) > 0.0 {
            // The teacher of an epoch is the student at the end of the one before.
            replica
                .load_teacher_bytes(&initial)
                .context("loading the teacher")?;
        }
    }
    let mut ring = connect_ring()?;
    tracing::info!(
        "rank {rank} of {world}: {} samples, {steps} steps per epoch, {} parameters",
        dataset.len(),
        replica.num_params()
    );

    let k = config.grad_accum;
    let mut global_step = reg.global_step;
    for epoch in reg.start_epoch as usize..config.epochs {
        // Micro-batch j of rank r reads virtual shard r * k + j of N * k: the same samples
        // land in the same (step, micro-batch) whatever the split between workers and
        // accumulation.
        let mut loaders = (0..k)
            .map(|j| {
                let loader = LoaderConfig {
                    height: config.height,
                    width: config.width,
                    batch_size: config.batch_size,
                    augment: config.augment,
                    seed: config.seed,
                    rank: rank * k + j,
                    world_size: world * k,
                    prefetch: 2,
                    skip_bad: config.skip_bad,
                    tie_break_noise: config.tie_break_noise,
                    ..LoaderConfig::default()
                };
                EpochLoader::new(Arc::clone(&dataset), loader, epoch as u64)
            })
            .collect::<Result<Vec<_>, _>>()?;
        let lr = config.optimizer.schedule.lr(config.optimizer.lr, epoch);
        for step in 0..steps {
            abort.check()?;
            *position.lock().expect("no panics under the lock") = Position {
                phase: Phase::Training,
                epoch: epoch as u32,
                step: step as u64,
            };
            let started = Instant::now();
            let batches: Vec<Batch> = loaders
                .iter_mut()
                .map(|l| {
                    l.next()
                        .ok_or_else(|| anyhow!("the loader ended before step {step}"))?
                        .context("loading a batch")
                })
                .collect::<Result<_>>()?;
            let loaded = Instant::now();
            let (terms, gradient) = replica.gradients(&batches, epoch);
            let (terms, computed, gradient) = if world == 1 {
                // Alone there is nothing to average: the gradient stays on the device, sparing
                // a round trip of every parameter through host memory each step (twice 100 MB
                // for the ResNet18 pair), and only its sum comes back, finite exactly when
                // every element is (or when the sum overflows, which is as fatal).
                let sum = to_host(gradient.clone().sum())[0];
                ensure!(
                    sum.is_finite(),
                    "the gradient of epoch {} step {step} is not finite",
                    epoch + 1
                );
                (terms.read(), Instant::now(), gradient)
            } else {
                let mut gradient = to_host(gradient);
                let terms = terms.read();
                let computed = Instant::now();
                if let Some(i) = gradient.iter().position(|v| !v.is_finite()) {
                    // Reduce anyway: every rank then sees the non-finite mean and stops alike.
                    tracing::error!(
                        "rank {rank}: the gradient of epoch {} step {step} is not finite (index {i})",
                        epoch + 1
                    );
                }
                block
                    .on(async { Ok(ring.all_reduce_mean(&mut gradient).await?) })
                    .with_context(|| format!("all-reducing the gradient of step {step}"))?;
                (terms, computed, replica.gradient_from_host(&gradient)?)
            };
            let reduced = Instant::now();
            replica.apply(gradient, epoch);
            let done = Instant::now();
            if global_step == reg.global_step {
                // On a GPU the first step compiles and autotunes every kernel shape.
                tracing::info!(
                    "rank {rank}: first step took {:.1} s (kernels compiled and tuned on a GPU's \
                     first run are kept in --kernel-cache)",
                    (done - started).as_secs_f64()
                );
            }
            global_step += 1;
            let images = batches.iter().map(Batch::len).sum::<usize>() as u32;
            // Hand the buffers back to be refilled: no page faults on fresh allocations.
            for (loader, batch) in loaders.iter().zip(batches) {
                loader.recycle(batch);
            }
            let report = StepReport {
                rank: rank as u32,
                epoch: epoch as u32,
                step: step as u64,
                steps_per_epoch: steps as u64,
                global_step,
                losses: losses(&terms),
                learning_rate: lr,
                images,
                step_seconds: (done - started).as_secs_f64(),
                data_seconds: (loaded - started).as_secs_f64(),
                compute_seconds: (computed - loaded).as_secs_f64(),
                allreduce_seconds: (reduced - computed).as_secs_f64(),
            };
            block.on(session.report_step(report))?;
        }
        drop(loaders);

        *position.lock().expect("no panics under the lock") = Position {
            phase: Phase::EpochEnd,
            epoch: epoch as u32,
            step: steps as u64,
        };
        let epoch_end = Instant::now();
        let mut stats = replica.running_stats_host();
        block
            .on(async { Ok(ring.all_reduce_mean(&mut stats).await?) })
            .context("averaging the BatchNorm statistics")?;
        replica.set_running_stats_host(&stats)?;
        let hash = replica.weights_hash();
        if rank == 0 {
            block
                .on(session.put_blob(blob(BlobKind::EpochWeights, epoch), replica.state_bytes()))?;
            block.on(session.put_blob(
                blob(BlobKind::EpochOptimizer, epoch),
                replica.optimizer_bytes(),
            ))?;
        }
        let end = block.on(session.epoch_end(EpochEndRequest {
            rank: rank as u32,
            epoch: epoch as u32,
            weights_hash: hash,
        }))?;
        tracing::info!("rank {rank}: epoch {} done, weights {hash:016x}", epoch + 1);
        if end.load_teacher {
            let teacher = block.on(session.get_blob(blob(BlobKind::EpochWeights, epoch)))?;
            replica
                .load_teacher_bytes(&teacher)
                .context("loading the teacher")?;
        }
        // Statistics averaged, weights uploaded (rank 0), checkpoint written, hashes compared,
        // teacher downloaded and loaded: the pause between two epochs.
        tracing::info!(
            "rank {rank}: epoch end (statistics, checkpoint, teacher broadcast) took {:.2} s",
            epoch_end.elapsed().as_secs_f64()
        );
        if end.finished {
            return Ok(());
        }
    }
    bail!("the coordinator did not end the run after the last epoch")
}

/// Runs async work from the synchronous training loop, unless the run is stopped first.
struct Blocker<'a> {
    runtime: &'a Runtime,
    abort: &'a Abort,
}

impl Blocker<'_> {
    fn on<T>(&self, work: impl Future<Output = Result<T>>) -> Result<T> {
        self.runtime.block_on(self.abort.guard(work))
    }
}

fn blob(kind: BlobKind, epoch: usize) -> BlobId {
    BlobId {
        kind: kind as i32,
        epoch: epoch as u32,
    }
}

fn losses(terms: &LossTerms) -> std::collections::HashMap<String, f64> {
    [
        ("total", terms.total),
        ("photometric", terms.photometric),
        ("distillation", terms.distillation),
        ("mask_kept", terms.mask_kept),
    ]
    .into_iter()
    .map(|(name, v)| (name.to_string(), f64::from(v)))
    .collect()
}
