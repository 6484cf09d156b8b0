//! The training loop of one replica: its share of every epoch, gradients averaged over the
//! ring each step, and the checkpoint handshake at an epoch's end and every
//! `--save-every-steps` (BatchNorm averaging, weight hash, checkpoint upload, and at an
//! epoch's end validation and the teacher download).

use std::collections::HashMap;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use allreduce::{Ring, RingError};
use anyhow::{Context, Result, anyhow, bail};
use burn::module::AutodiffModule;
use burn::tensor::Tensor;
use burn::tensor::backend::AutodiffBackend;
use bytes::Bytes;
use config::TrainConfig;
use data::loader::{Batch, DatasetOptions, EpochLoader, LoaderConfig, TripletDataset};
use model::train::{DeviceBatch, LossTerms, PendingLossTerms, Replica, to_host};
use model::validation::validation_maps;
use proto::{
    BlobId, BlobKind, CheckpointRequest, Phase, Picture, Progress, ReadyRequest, RegisterReply,
    StepReport,
};
use sha2::{Digest, Sha256};
use tokio::runtime::Runtime;

use crate::finite::{self, NonFinite};
use crate::heartbeat::Abort;
use crate::held_out::{Validator, figures};
use crate::ring_join::RingJoin;
use crate::session::Session;
use crate::val_pictures::{SHOWN, pictures};

mod rejoin;

use rejoin::RingFailed;

/// Everything a replica needs besides its backend.
pub struct Setup<'a> {
    pub runtime: &'a Runtime,
    pub session: Session,
    pub registration: RegisterReply,
    pub config: TrainConfig,
    /// Joins the ring once every worker is ready, and again when it re-forms.
    pub ring: RingJoin,
    pub abort: Abort,
    pub progress: Arc<Mutex<Progress>>,
}

/// Trains every epoch left of the run; returns when the coordinator ends it. With
/// `--max-restarts`, a ring that fails re-forms and the run goes on where the coordinator
/// says.
pub fn train<B: AutodiffBackend>(device: B::Device, setup: Setup) -> Result<()> {
    let reg = &setup.registration;
    let mut from = (reg.start_epoch as usize, reg.start_step as usize);
    let mut trainer = Trainer::<B>::start(device, setup)?;
    loop {
        match trainer.train_from(from) {
            Ok(()) => return Ok(()),
            Err(error) => match error.downcast::<RingFailed>() {
                Ok(failed) if trainer.config.max_restarts > 0 => from = trainer.recover(failed)?,
                Ok(failed) => return Err(failed.into()),
                Err(error) => return Err(error),
            },
        }
    }
}

/// One replica between its epochs: the networks, the data, the ring and where it stands.
struct Trainer<'a, B: AutodiffBackend> {
    block: Blocker<'a>,
    session: Session,
    config: TrainConfig,
    rank: usize,
    world: usize,
    steps_per_epoch: usize,
    dataset: Arc<TripletDataset>,
    replica: Replica<B>,
    device: B::Device,
    /// The held-out split, when the run validates.
    validator: Option<Validator>,
    ring: Ring,
    progress: Arc<Mutex<Progress>>,
    /// Optimiser steps done in the run, and at this process's start.
    global_step: u64,
    first_global_step: u64,
    join: RingJoin,
    /// The generation of the ring this rank is in.
    generation: u32,
    /// The BatchNorm statistics every replica held after the last step (with restarts):
    /// a step's forward pass moves them before its all-reduce, so a step that fails there
    /// leaves them past the state the run goes on from.
    agreed_stats: Vec<f32>,
}

/// When each phase of a step ended.
struct StepClock {
    started: Instant,
    loaded: Instant,
    computed: Instant,
    reduced: Instant,
    done: Instant,
}

impl<'a, B: AutodiffBackend> Trainer<'a, B> {
    /// Opens the split, builds the networks, agrees with the others on the epoch's length,
    /// takes the run's initial weights (and, resuming, optimizer and teacher) and joins the
    /// ring.
    fn start(device: B::Device, setup: Setup<'a>) -> Result<Self> {
        let Setup {
            runtime,
            mut session,
            registration: reg,
            config,
            ring: mut join,
            abort,
            progress,
        } = setup;
        let block = Blocker { runtime, abort };
        let rank = reg.rank as usize;
        let dataset = Arc::new(open_dataset(&config)?);
        let mut replica = Replica::<B>::new(&config, &device).context("building the networks")?;
        log_pretrained(&replica);
        let ready = block.on(session.ready(ReadyRequest {
            rank: rank as u32,
            num_samples: dataset.len() as u64,
            num_parameters: replica.num_params() as u64,
            num_bn_stats: replica.running_stats_host().len() as u64,
        }))?;
        // After Ready: the coordinator sizes uploads by what every worker reported there.
        if reg.upload_initial_weights {
            let id = initial_blob(BlobKind::InitialWeights);
            block.on(session.put_blob(id, replica.state_bytes()))?;
        }
        load_initial_state(&block, &mut session, &reg, &config, &mut replica)?;
        let replica_stats = replica.running_stats_host();
        let validator = Validator::open(&config, rank, reg.world_size as usize)?;
        let ring = join.connect(runtime, &block.abort)?;
        let steps_per_epoch = ready.steps_per_epoch as usize;
        tracing::info!(
            "rank {rank} of {}: {} samples, {steps_per_epoch} steps per epoch, {} parameters",
            reg.world_size,
            dataset.len(),
            replica.num_params()
        );
        Ok(Trainer {
            block,
            session,
            config,
            rank,
            world: reg.world_size as usize,
            steps_per_epoch,
            dataset,
            replica,
            device,
            validator,
            ring,
            progress,
            global_step: reg.global_step,
            first_global_step: reg.global_step,
            join,
            generation: reg.generation,
            agreed_stats: replica_stats,
        })
    }

    /// Trains from step `step` of epoch `epoch` to the run's end.
    fn train_from(&mut self, (epoch, step): (usize, usize)) -> Result<()> {
        let mut first_step = step;
        for epoch in epoch..self.config.epochs {
            self.train_epoch(epoch, std::mem::take(&mut first_step))?;
            if self.checkpoint(epoch, self.steps_per_epoch)? {
                return Ok(());
            }
        }
        bail!("the coordinator did not end the run after the last epoch")
    }

    /// This rank's loaders of `epoch` from its step `first_step`, one per micro-batch.
    /// Micro-batch j of rank r reads virtual shard r * k + j of N * k: the same samples land
    /// in the same (step, micro-batch) whatever the split between workers and accumulation.
    fn loaders(&self, epoch: usize, first_step: usize) -> Result<Vec<EpochLoader>> {
        let config = &self.config;
        let k = config.grad_accum;
        (0..k)
            .map(|j| {
                let loader = LoaderConfig {
                    height: config.height,
                    width: config.width,
                    batch_size: config.batch_size,
                    augment: config.augment,
                    seed: config.seed,
                    rank: self.rank * k + j,
                    world_size: self.world * k,
                    prefetch: 2,
                    skip_bad: config.skip_bad,
                    tie_break_draws: config.tie_break_draws(),
                    first_batch: first_step,
                    ..LoaderConfig::default()
                };
                Ok(EpochLoader::new(
                    Arc::clone(&self.dataset),
                    loader,
                    epoch as u64,
                )?)
            })
            .collect()
    }

    /// Trains `epoch` from its step `first_step` (above 0 resuming inside it) up to its last,
    /// checkpointing inside it where the run asks to.
    fn train_epoch(&mut self, epoch: usize, first_step: usize) -> Result<()> {
        let mut loaders = self.loaders(epoch, first_step)?;
        let mut next = None;
        for step in first_step..self.steps_per_epoch {
            self.block.abort.check()?;
            self.set_progress(Phase::Training, epoch, step);
            let report = self.step(&mut loaders, &mut next, epoch, step)?;
            self.block.on(self.session.report_step(report))?;
            let done = step + 1;
            if done < self.steps_per_epoch && self.config.saves_after(self.global_step) {
                self.checkpoint(epoch, done)?;
            }
        }
        Ok(())
    }

    /// One optimiser step: load, compute, average with the other ranks, apply. `next` holds
    /// the step's batches when the step before loaded them, and this step loads the next
    /// one's while the device computes.
    fn step(
        &mut self,
        loaders: &mut [EpochLoader],
        next: &mut Option<Result<StepBatches<B>>>,
        epoch: usize,
        step: usize,
    ) -> Result<StepReport> {
        let started = Instant::now();
        let batches = match next.take() {
            Some(batches) => batches?,
            None => self.load(loaders, step)?,
        };
        let loaded = Instant::now();
        let (images, skipped) = (batches.images, batches.skipped);
        let trained = batches.trained;
        let own = (!trained.is_empty()).then(|| self.replica.gradients_of(trained, epoch));
        // Queued, not waited for: the next step's batches are read and uploaded meanwhile.
        if step + 1 < self.steps_per_epoch {
            *next = Some(self.load(loaders, step + 1));
        }
        let Reduced {
            terms,
            computed,
            gradient,
        } = self.reduce(own, epoch, step)?;
        let reduced = Instant::now();
        if let Some(gradient) = gradient {
            self.replica.apply(gradient, epoch);
        }
        let clock = StepClock {
            started,
            loaded,
            computed,
            reduced,
            done: Instant::now(),
        };
        if self.global_step == self.first_global_step {
            // On a GPU the first step compiles and autotunes every kernel shape.
            tracing::info!(
                "rank {}: first step took {:.1} s (kernels compiled and tuned on a GPU's \
                 first run are kept in --kernel-cache)",
                self.rank,
                (clock.done - clock.started).as_secs_f64()
            );
        }
        self.global_step += 1;
        Ok(self.report(epoch, step, terms.as_ref(), (images, skipped), &clock))
    }

    /// Step `step`'s micro-batches, one from each loader, the trained ones on the device.
    fn load(&self, loaders: &mut [EpochLoader], step: usize) -> Result<StepBatches<B>> {
        let batches: Vec<Batch> = loaders
            .iter_mut()
            .map(|l| {
                l.next()
                    .ok_or_else(|| anyhow!("the loader ended before step {step}"))?
                    .context("loading a batch")
            })
            .collect::<Result<_>>()?;
        // A micro-batch --skip-bad emptied is not trained on: a batch of nothing has no loss.
        let (trained, emptied): (Vec<Batch>, Vec<Batch>) =
            batches.into_iter().partition(|b| !b.is_empty());
        let images = trained.iter().map(Batch::len).sum::<usize>() as u32;
        let skipped = emptied.len() as u32;
        // Hand the emptied buffers back to be refilled: no page faults on fresh allocations.
        // Any loader takes any batch, as they all load batches of one size. The trained
        // batches' buffers move to the device.
        for (loader, batch) in loaders.iter().cycle().zip(emptied) {
            loader.recycle(batch);
        }
        Ok(StepBatches {
            trained: trained
                .into_iter()
                .map(|b| self.replica.upload(b))
                .collect(),
            images,
            skipped,
        })
    }

    /// The gradient averaged over the ring (kept on the device when alone), the step's loss
    /// terms, and when the computation ended (reading either waits for the device). `own` is
    /// this rank's loss terms and gradient, `None` when --skip-bad emptied every micro-batch:
    /// it then adds a zero gradient, or alone has nothing to apply.
    fn reduce(
        &mut self,
        own: Option<OwnStep<B::InnerBackend>>,
        epoch: usize,
        step: usize,
    ) -> Result<Reduced<B::InnerBackend>> {
        if self.world == 1 {
            return alone(own, epoch, step);
        }
        let (terms, mut gradient) = match own {
            Some((terms, gradient)) => (Some(terms.read()), to_host(gradient)),
            None => (None, vec![0.0; self.replica.num_params()]),
        };
        let computed = Instant::now();
        let fault = terms
            .as_ref()
            .and_then(|terms| finite::check(terms, &gradient).err());
        if fault.is_some() {
            finite::poison(&mut gradient);
        }
        let stats_len = self.append_stats(&mut gradient);
        let ring = &mut self.ring;
        let reduced = self
            .block
            .on(async { Ok(ring.all_reduce_mean(&mut gradient).await) })?;
        match reduced {
            Ok(()) => {}
            Err(RingError::NonFinite { .. }) => return Err(self.refuse_step(fault, epoch, step)),
            Err(source) => {
                let what = format!("all-reducing the gradient of step {}", step + 1);
                return Err(RingFailed { what, source }.into());
            }
        }
        if stats_len > 0 {
            self.agreed_stats = gradient.split_off(gradient.len() - stats_len);
            self.replica.set_running_stats_host(&self.agreed_stats)?;
        }
        let gradient = self.replica.gradient_from_host(&gradient)?;
        Ok(Reduced {
            terms,
            computed,
            gradient: Some(gradient),
        })
    }

    /// With restarts every rank must hold the whole state after each step: the BatchNorm
    /// statistics travel behind the gradient, averaged as at an epoch's end. Returns how
    /// many values were appended.
    fn append_stats(&self, gradient: &mut Vec<f32>) -> usize {
        if self.config.max_restarts == 0 {
            return 0;
        }
        let stats = self.replica.running_stats_host();
        gradient.extend_from_slice(&stats);
        stats.len()
    }

    /// The error that ends a step whose averaged gradient is not finite. The rank where it
    /// arose says so at once; the others wait for the coordinator's stop, which carries
    /// that rank's words (the first failure reported is the reason the run keeps).
    fn refuse_step(&self, fault: Option<NonFinite>, epoch: usize, step: usize) -> anyhow::Error {
        if let Some(fault) = fault {
            return refused(fault, epoch, step);
        }
        let waited = self.block.on(async {
            tokio::time::sleep(NON_FINITE_WAIT).await;
            Ok(())
        });
        match waited {
            Err(stopped) => stopped,
            Ok(()) => anyhow!(
                "the averaged gradient of step {} of epoch {} is not finite, though every \
                 value of this rank's was (the sum overflowed?); the step is not applied",
                step + 1,
                epoch + 1
            ),
        }
    }

    fn report(
        &self,
        epoch: usize,
        step: usize,
        terms: Option<&LossTerms>,
        (images, skipped_batches): (u32, u32),
        clock: &StepClock,
    ) -> StepReport {
        let seconds = |from: Instant, to: Instant| (to - from).as_secs_f64();
        StepReport {
            rank: self.rank as u32,
            epoch: epoch as u32,
            step: step as u64,
            steps_per_epoch: self.steps_per_epoch as u64,
            global_step: self.global_step,
            losses: terms.map(losses).unwrap_or_default(),
            learning_rate: self
                .config
                .optimizer
                .schedule
                .lr(self.config.optimizer.lr, epoch),
            images,
            step_seconds: seconds(clock.started, clock.done),
            data_seconds: seconds(clock.started, clock.loaded),
            compute_seconds: seconds(clock.loaded, clock.computed),
            allreduce_seconds: seconds(clock.computed, clock.reduced),
            skipped_batches,
        }
    }

    /// A checkpoint after `step` steps of `epoch`, the epoch's end when that is all of them:
    /// BatchNorm statistics averaged, at the end the validation, weights uploaded (rank 0),
    /// checkpoint written and fingerprints compared by the coordinator (each rank's weights
    /// hash, and the digest of the bytes rank 0 uploads, which the checkpoint must be), at the
    /// end the teacher loaded from this rank's own weights. Returns whether the run is
    /// finished.
    fn checkpoint(&mut self, epoch: usize, step: usize) -> Result<bool> {
        let at_end = step == self.steps_per_epoch;
        self.set_progress(Phase::Checkpointing, epoch, step);
        let started = Instant::now();
        let mut stats = self.replica.running_stats_host();
        let ring = &mut self.ring;
        self.block
            .on(async { Ok(ring.all_reduce_mean(&mut stats).await?) })
            .context("averaging the BatchNorm statistics")?;
        self.replica.set_running_stats_host(&stats)?;
        self.agreed_stats = stats;
        let (validation, pictures) = match at_end {
            true => self.validate(epoch)?,
            false => Default::default(),
        };
        let hash = self.replica.weights_hash();
        // Shared, not copied, between the upload and the teacher.
        let weights = Bytes::from(self.replica.state_bytes());
        refuse_non_finite("the weights", &weights, epoch)?;
        let weights_sha256 = format!("{:x}", Sha256::digest(&weights));
        if self.rank == 0 {
            let optimizer = self.replica.optimizer_bytes();
            refuse_non_finite("the optimizer state", &optimizer, epoch)?;
            let id = |kind| epoch_blob(kind, epoch, step);
            let session = &mut self.session;
            self.block
                .on(session.put_blob(id(BlobKind::CheckpointWeights), weights.clone()))?;
            self.block
                .on(session.put_blob(id(BlobKind::CheckpointOptimizer), optimizer))?;
        }
        let end = self.block.on(self.session.checkpoint(CheckpointRequest {
            rank: self.rank as u32,
            epoch: epoch as u32,
            step: step as u64,
            weights_hash: hash,
            weights_sha256,
            validation,
            pictures,
        }))?;
        let point = match at_end {
            true => format!("epoch {} done", epoch + 1),
            false => format!("step {step} of epoch {} checkpointed", epoch + 1),
        };
        tracing::info!("rank {}: {point}, weights {hash:016x}", self.rank);
        if end.load_teacher {
            // The coordinator found every rank's digest equal to the checkpoint's: this rank's
            // own weights are the teacher, with no download (a joiner downloads them).
            self.replica
                .load_teacher_bytes(&weights)
                .context("loading the teacher")?;
        }
        tracing::info!(
            "rank {}: checkpoint (statistics, upload{}) took {:.2} s",
            self.rank,
            if at_end { ", validation, teacher" } else { "" },
            started.elapsed().as_secs_f64()
        );
        Ok(end.finished)
    }

    /// The held-out split's figures for the weights of the end of `epoch`, the same on every
    /// rank, and on rank 0 the pictures of its first frames (none when the run does not
    /// validate).
    fn validate(&mut self, epoch: usize) -> Result<(HashMap<String, f64>, Vec<Picture>)> {
        let Some(validator) = &mut self.validator else {
            return Ok(Default::default());
        };
        let started = Instant::now();
        let networks = self.replica.student().valid();
        let (mut sums, first) = validator.local_sums(&networks, &self.config, &self.device);
        let shown = first.filter(|_| self.rank == 0).map(|batch| {
            let teacher = self.replica.teacher.as_ref();
            let n = SHOWN.min(batch.len());
            let maps = validation_maps(&networks, teacher, &batch, n, &self.config, &self.device);
            pictures(&maps, n, self.config.height, self.config.width)
        });
        let ring = &mut self.ring;
        self.block
            .on(async { Ok(ring.all_reduce_mean(&mut sums).await?) })
            .context("summing the validation figures")?;
        tracing::info!(
            "rank {}: validation of epoch {} took {:.2} s",
            self.rank,
            epoch + 1,
            started.elapsed().as_secs_f64()
        );
        Ok((figures(&sums), shown.unwrap_or_default()))
    }

    /// What the heartbeat tells the coordinator this rank is doing.
    fn set_progress(&self, phase: Phase, epoch: usize, step: usize) {
        *self.progress.lock().expect("no panics under the lock") = Progress {
            phase,
            epoch: epoch as u32,
            step: step as u64,
        };
    }
}

/// What loading the ImageNet weights used and left.
fn log_pretrained<B: AutodiffBackend>(replica: &Replica<B>) {
    for loaded in replica.pretrained() {
        tracing::info!("{loaded}");
        let report = &loaded.report;
        let network = &loaded.network;
        tracing::debug!("{network}: unused keys: {}", report.unused.join(", "));
        tracing::debug!(
            "{network}: kept their initialisation: {}",
            report.kept.join(", ")
        );
    }
}

/// The run's initial weights into `replica` and, resuming, its optimizer state and teacher:
/// a checkpoint's, or for a replacement of a lost rank the re-formed ring's.
fn load_initial_state<B: AutodiffBackend>(
    block: &Blocker,
    session: &mut Session,
    reg: &RegisterReply,
    config: &TrainConfig,
    replica: &mut Replica<B>,
) -> Result<()> {
    let [weights, optimizer, teacher] = match reg.generation {
        0 => [
            BlobKind::InitialWeights,
            BlobKind::InitialOptimizer,
            BlobKind::InitialTeacher,
        ],
        _ => [
            BlobKind::RecoveryWeights,
            BlobKind::RecoveryOptimizer,
            BlobKind::RecoveryTeacher,
        ],
    };
    let id = |kind| epoch_blob(kind, reg.generation as usize, 0);
    let initial = block.on(session.get_blob(id(weights)))?;
    replica
        .load_state_bytes(&initial)
        .context("loading the initial weights")?;
    if !reg.resume {
        return Ok(());
    }
    let moments = block.on(session.get_blob(id(optimizer)))?;
    replica
        .load_optimizer_bytes(&moments)
        .context("loading the optimizer state")?;
    // A frozen teacher came from its folder with the replica.
    if config.teacher_from_last_epoch(reg.start_epoch as usize) {
        // The teacher of an epoch is the student at the end of the one before: the
        // checkpoint's weights at an epoch's start, a file of its own inside one.
        let bytes = match (reg.start_step, reg.generation) {
            (0, 0) => initial,
            _ => block.on(session.get_blob(id(teacher)))?,
        };
        replica
            .load_teacher_bytes(&bytes)
            .context("loading the teacher")?;
    }
    Ok(())
}

/// The split, with what was skipped said once.
fn open_dataset(config: &TrainConfig) -> Result<TripletDataset> {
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
    Ok(dataset)
}

/// Runs async work from the synchronous training loop, unless the run is stopped first.
struct Blocker<'a> {
    runtime: &'a Runtime,
    abort: Abort,
}

impl Blocker<'_> {
    fn on<T>(&self, work: impl Future<Output = Result<T>>) -> Result<T> {
        self.runtime.block_on(self.abort.guard(work))
    }
}

/// An initial blob: of no epoch.
fn initial_blob(kind: BlobKind) -> BlobId {
    epoch_blob(kind, 0, 0)
}

/// An epoch's blob after `step` of its steps.
fn epoch_blob(kind: BlobKind, epoch: usize, step: usize) -> BlobId {
    BlobId {
        kind: kind as i32,
        epoch: epoch as u32,
        step: step as u64,
    }
}

fn losses(terms: &LossTerms) -> HashMap<String, f64> {
    finite::named(terms)
        .into_iter()
        .map(|(name, v)| (name.to_string(), f64::from(v)))
        .collect()
}

/// How long a rank whose own step was finite waits for the stop that the rank at fault
/// causes (heartbeats come every 2 s) before it fails with its own, vaguer, words.
const NON_FINITE_WAIT: Duration = Duration::from_secs(10);

/// The error of a step refused for `fault`.
fn refused(fault: NonFinite, epoch: usize, step: usize) -> anyhow::Error {
    anyhow!(
        "{fault} in step {} of epoch {}; the step is not applied",
        step + 1,
        epoch + 1
    )
}

/// Fails when `blob` (`what` at the end of `epoch`) holds a value that is not finite: it
/// must never become a checkpoint.
fn refuse_non_finite(what: &str, blob: &[u8], epoch: usize) -> Result<()> {
    let found = finite::first_non_finite(blob)
        .with_context(|| format!("reading back {what} at the end of epoch {}", epoch + 1))?;
    match found {
        None => Ok(()),
        Some((tensor, index)) => bail!(
            "{what} at the end of epoch {} hold a value that is not finite ({tensor}, index \
             {index}): no checkpoint is written of them",
            epoch + 1
        ),
    }
}

/// A lone rank's step: nothing to average, so the gradient stays on the device, sparing a
/// round trip of every parameter through host memory each step (twice 100 MB for the
/// ResNet18 pair), and only its sum comes back, finite exactly when every element is (or
/// when the sum overflows, which is as fatal). `None` when --skip-bad emptied the step.
fn alone<B: burn::tensor::backend::Backend>(
    own: Option<OwnStep<B>>,
    epoch: usize,
    step: usize,
) -> Result<Reduced<B>> {
    let Some((terms, gradient)) = own else {
        return Ok(Reduced::nothing());
    };
    let sum = to_host(gradient.clone().sum());
    let terms = terms.read();
    if let Err(fault) = finite::check(&terms, &sum) {
        return Err(refused(fault.without_index(), epoch, step));
    }
    Ok(Reduced {
        terms: Some(terms),
        computed: Instant::now(),
        gradient: Some(gradient),
    })
}

/// A step's micro-batches on the device, and what its report counts of them.
struct StepBatches<B: AutodiffBackend> {
    trained: Vec<DeviceBatch<B>>,
    /// Samples trained on.
    images: u32,
    /// Micro-batches --skip-bad emptied.
    skipped: u32,
}

/// This rank's loss terms and gradient of a step, still on the device.
type OwnStep<B> = (PendingLossTerms<B>, Tensor<B, 1>);

/// What the all-reduce of one step gave.
struct Reduced<B: burn::tensor::backend::Backend> {
    /// This rank's loss terms, if it trained.
    terms: Option<LossTerms>,
    computed: Instant,
    /// What to apply; `None` alone with nothing trained.
    gradient: Option<Tensor<B, 1>>,
}

impl<B: burn::tensor::backend::Backend> Reduced<B> {
    fn nothing() -> Self {
        Reduced {
            terms: None,
            computed: Instant::now(),
            gradient: None,
        }
    }
}
