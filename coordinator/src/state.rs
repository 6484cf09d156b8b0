//! What the coordinator knows about a run, and every rule of how it changes: registration
//! and credentials, the agreed epoch length, who uploads which blob and how large it may be,
//! the epoch-end agreement, heartbeats and the stop. Plain data with methods, so each rule is
//! tested without a server; [`crate::run::Run`] shares it between the handlers.

use std::collections::HashMap;
use std::ops::Range;
use std::time::{Duration, Instant};

use bytes::Bytes;
use config::TrainConfig;
use proto::blob::describe;
use proto::credential::Credential;
use proto::{BlobId, BlobKind, CheckpointRequest, Phase, Progress, ReadyRequest, StepReport};
use tonic::metadata::MetadataMap;

use crate::credentials::Credentials;
use crate::mark::{Mark, Point};
use crate::recovery::{Recovery, Reformed};
use crate::tally::EpochTally;

/// A training worker whose position has not moved for this many times `--heartbeat-timeout`
/// (20 min at its default of 60 s) is stalled and the run stops. Generous on purpose: a
/// GPU's first step compiles and tunes kernels for minutes (over 200 s measured on an H100,
/// with no end seen), and a peer stalled inside the ring is named sooner by the workers'
/// own `--ring-timeout` (900 s by default). What this catches is what no deadline can: a
/// trainer stuck in its computation while its heartbeat, a task of its own, goes on.
pub const STALL_FACTOR: u32 = 20;

/// Names a blob the coordinator holds: its kind and, for an epoch's blobs, the epoch and
/// the steps of it done (all of them at its end), as on the wire.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct BlobKey {
    pub kind: BlobKind,
    pub epoch: u32,
    pub step: u64,
}

impl BlobKey {
    /// An initial blob: no epoch or step.
    pub fn initial(kind: BlobKind) -> Self {
        BlobKey::at(kind, 0, 0)
    }

    pub fn at(kind: BlobKind, epoch: u32, step: u64) -> Self {
        BlobKey { kind, epoch, step }
    }

    /// The key of a blob named on the wire; an unknown or missing kind is an error.
    pub fn from_wire(id: &BlobId) -> Result<Self, StateError> {
        match BlobKind::try_from(id.kind) {
            Ok(BlobKind::Unspecified) | Err(_) => Err(StateError::NoBlobKind),
            Ok(kind) => Ok(BlobKey::at(kind, id.epoch, id.step)),
        }
    }

    /// `kind (epoch N)`, for messages.
    fn describe(self) -> String {
        describe(&BlobId {
            kind: self.kind as i32,
            epoch: self.epoch,
            step: self.step,
        })
    }
}

/// Room in a blob beyond its 4 bytes a value: the safetensors header (names, shapes,
/// offsets: some 100 bytes a tensor, a few hundred kilobytes for the largest network) and
/// any integer buffers a network keeps outside its parameters.
pub const BLOB_SLACK_BYTES: u64 = 16 << 20;

/// The model's size, as every worker reported it when ready: what bounds each blob.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct ModelSize {
    pub parameters: u64,
    pub statistics: u64,
}

impl ModelSize {
    /// The most bytes a blob of `kind` holds for this model: weights and BatchNorm
    /// statistics, or the optimizer's two moments a parameter, as f32, and the slack.
    pub fn max_blob_bytes(self, kind: BlobKind) -> u64 {
        let values = match kind {
            BlobKind::InitialWeights
            | BlobKind::CheckpointWeights
            | BlobKind::InitialTeacher
            | BlobKind::RecoveryWeights
            | BlobKind::RecoveryTeacher => self.parameters.saturating_add(self.statistics),
            BlobKind::InitialOptimizer
            | BlobKind::CheckpointOptimizer
            | BlobKind::RecoveryOptimizer => self.parameters.saturating_mul(2),
            BlobKind::Unspecified => 0,
        };
        values.saturating_mul(4).saturating_add(BLOB_SLACK_BYTES)
    }
}

/// What a replica says its weights are at a checkpoint: the steps of the epoch done, their
/// `weights_hash`, and the SHA-256 of the bytes rank 0 uploads of them (64 lowercase hex
/// digits).
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Fingerprint {
    pub step: u64,
    pub hash: u64,
    pub sha256: String,
}

impl Fingerprint {
    fn describe(&self) -> String {
        let short = self.sha256.get(..16).unwrap_or(&self.sha256);
        format!(
            "{:016x} sha256 {short}.. after step {}",
            self.hash, self.step
        )
    }
}

/// Why a worker's request cannot be granted (or the run cannot go on).
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum StateError {
    #[error("the run is stopped: {0}")]
    Stopped(String),
    #[error("the run already has its {0} workers")]
    Full(usize),
    #[error("rank {0} is not registered in this run")]
    UnknownRank(u32),
    #[error(
        "no credential for {}: every call after Register carries the {} its RegisterReply gave",
        for_rank(.0), proto::credential::CREDENTIAL_HEADER
    )]
    NoCredential(Option<u32>),
    #[error("wrong credential for {}", for_rank(.0))]
    WrongCredential(Option<u32>),
    #[error("rank {rank} ended epoch {epoch}, the run is in epoch {expected}")]
    WrongEpoch {
        rank: usize,
        epoch: u64,
        expected: u64,
    },
    #[error(
        "rank {rank} checkpointed after step {step} of the epoch; the run takes one after step \
         {} up to its {steps_per_epoch} steps",
        after + 1
    )]
    WrongStep {
        rank: usize,
        step: u64,
        after: u64,
        steps_per_epoch: u64,
    },
    #[error("rank {0}'s weights_sha256 is not 64 lowercase hex digits")]
    MalformedDigest(usize),
    #[error(
        "the workers disagree on the number of {what} ({listing}): do they read the same data and configuration?"
    )]
    Disagree { what: &'static str, listing: String },
    #[error(
        "the split has {samples} samples: too few for one step of {workers} workers x {grad_accum} micro-batches x batch {batch_size}"
    )]
    TooFewSamples {
        samples: u64,
        workers: usize,
        grad_accum: usize,
        batch_size: usize,
    },
    #[error("no blob kind given")]
    NoBlobKind,
    #[error("rank {rank} may not upload {blob}: only rank 0 uploads")]
    NotUploader { rank: usize, blob: String },
    #[error("the coordinator does not take {blob} now: {why}")]
    UploadRefused { blob: String, why: String },
    #[error(
        "{blob} of {len} bytes is refused: a model of {} parameters and {} statistics needs \
         at most {cap}",
        size.parameters, size.statistics
    )]
    TooLarge {
        blob: String,
        len: u64,
        cap: u64,
        size: ModelSize,
    },
    #[error("{0} is not served in this run")]
    NotServed(String),
    #[error("the replicas diverged: their weights differ in epoch {epoch} ({listing})")]
    Diverged { epoch: u32, listing: String },
    #[error("a checkpoint of epoch {0} was agreed without rank 0's upload")]
    MissingUpload(u32),
    #[error("rank {0} is in no ring that failed: nothing to recover")]
    NotRecovering(usize),
}

fn for_rank(rank: &Option<u32>) -> String {
    rank.map_or("this call".to_string(), |r| format!("rank {r}"))
}

/// A registered worker.
#[derive(Debug)]
pub struct Registration {
    pub peer_address: String,
    pub hostname: String,
    last_seen: Instant,
    /// The position of its last heartbeat, and since when it has not changed.
    progress: Option<Progress>,
    moved: Instant,
    /// Its process id, as it said.
    pid: u32,
    /// The generation of the ring it joined at registration: above 0 for a worker that
    /// replaced a lost one.
    pub generation: u32,
    /// Lost (`--max-restarts`), until a worker registers in its place.
    lost: bool,
}

impl Registration {
    fn describe(&self, rank: usize) -> String {
        format!("rank {rank} ({} at {})", self.hostname, self.peer_address)
    }
}

/// A checkpoint every replica reached with the same weights: what writing it needs.
#[derive(Debug)]
pub struct Agreed {
    /// Where the run goes on from it.
    pub mark: Mark,
    /// The epoch it is of, and that epoch's steps done (all at its end).
    pub epoch: u32,
    pub step: u64,
    pub weights_hash: u64,
    /// What `weights` must hash to: the bytes every replica says it holds.
    pub weights_sha256: String,
    pub weights: Bytes,
    pub optimizer: Bytes,
    /// The epoch's teacher, for a checkpoint inside it (when the epoch has one).
    pub teacher: Option<Bytes>,
    /// The epoch's figures: all of them at its end, its steps so far inside it.
    pub summary: records::EpochSummary,
    /// Rank 0's validation pictures, at an epoch's end.
    pub pictures: Vec<proto::Picture>,
    pub num_samples: u64,
}

/// A checkpoint's blobs a resumed run starts from, and where in its first epoch.
#[derive(Debug)]
pub struct Initial {
    pub weights: Bytes,
    pub optimizer: Bytes,
    /// The first epoch's teacher, for a checkpoint inside it.
    pub teacher: Option<Bytes>,
    /// The steps of the first epoch done: above 0 for a checkpoint inside it.
    pub step: u64,
}

/// The run's state. Ranks are indices into the registration order.
#[derive(Debug)]
pub struct RunState {
    world: usize,
    /// The epochs this start of the run trains, 0-based.
    epochs: Range<u32>,
    /// Where this start begins: the first epoch, and its steps done before.
    start: Mark,
    /// A checkpoint provided the initial weights and optimizer state.
    resume: bool,
    workers: Vec<Registration>,
    credentials: Credentials,
    ready: Vec<Option<ReadyRequest>>,
    steps_per_epoch: Option<u64>,
    num_samples: u64,
    /// The model's size once every worker is ready and they agree on it.
    model_size: Option<ModelSize>,
    blobs: HashMap<BlobKey, Bytes>,
    /// The teacher of the epoch in progress, for its checkpoints inside it.
    teacher: Option<Bytes>,
    /// Each rank's fingerprint at the checkpoint in progress, once it has reported it.
    fingerprints: Vec<Option<Fingerprint>>,
    /// The newest checkpoint the replicas agreed on, and the newest written.
    agreed: Option<Mark>,
    checkpointed: Option<Mark>,
    tally: EpochTally,
    finished: Vec<bool>,
    stopped: Option<String>,
    pub recovery: Recovery,
}

impl RunState {
    /// A run of `world` workers training `epochs`, replacing up to `max_restarts` lost ones;
    /// a resumed one starts holding the checkpoint's blobs.
    pub fn new(
        world: usize,
        epochs: Range<u32>,
        initial: Option<Initial>,
        max_restarts: u32,
    ) -> Self {
        let resume = initial.is_some();
        let mut start = Mark::epoch_start(epochs.start as usize);
        let mut blobs = HashMap::new();
        let mut teacher = None;
        if let Some(initial) = initial {
            start.step = initial.step;
            // At an epoch's start the checkpoint is the student of the epoch before.
            teacher = initial.teacher.or_else(|| Some(initial.weights.clone()));
            if let Some(bytes) = teacher.as_ref().filter(|_| initial.step > 0) {
                blobs.insert(BlobKey::initial(BlobKind::InitialTeacher), bytes.clone());
            }
            blobs.insert(BlobKey::initial(BlobKind::InitialWeights), initial.weights);
            blobs.insert(
                BlobKey::initial(BlobKind::InitialOptimizer),
                initial.optimizer,
            );
        }
        RunState {
            world,
            epochs,
            start,
            resume,
            workers: Vec::new(),
            credentials: Credentials::default(),
            ready: vec![None; world],
            steps_per_epoch: None,
            num_samples: 0,
            model_size: None,
            blobs,
            teacher,
            fingerprints: vec![None; world],
            agreed: None,
            checkpointed: None,
            tally: EpochTally::default(),
            finished: vec![false; world],
            stopped: None,
            recovery: Recovery::new(max_restarts),
        }
    }

    /// Gives the next rank to a worker (a lost one's while the ring re-forms), and the
    /// credential its later calls carry.
    pub fn register(
        &mut self,
        peer_address: &str,
        hostname: &str,
    ) -> Result<(usize, Credential), StateError> {
        let now = Instant::now();
        let registration = |generation| Registration {
            peer_address: peer_address.to_string(),
            hostname: hostname.to_string(),
            last_seen: now,
            progress: None,
            moved: now,
            pid: 0,
            generation,
            lost: false,
        };
        if let Some((rank, generation)) = self.recovery.replace() {
            self.workers[rank] = registration(generation);
            self.ready[rank] = None;
            self.provide_teacher();
            return Ok((rank, self.credentials.reissue(rank)));
        }
        if self.workers.len() == self.world {
            return Err(StateError::Full(self.world));
        }
        self.workers.push(registration(0));
        if self.workers.len() == self.world {
            // The workers heartbeat once their registration is answered, which is when the
            // last one joins: only from then may their silence count against them (the
            // coordinator's --register-timeout covers the wait for a late joiner).
            for worker in &mut self.workers {
                worker.last_seen = now;
                worker.moved = now;
            }
        }
        Ok((self.workers.len() - 1, self.credentials.issue()))
    }

    pub fn registered(&self) -> usize {
        self.workers.len()
    }

    /// Records the process id rank `rank` said it runs as.
    pub fn note_pid(&mut self, rank: usize, pid: u32) {
        self.workers[rank].pid = pid;
    }

    /// The registration of `rank`, if it is registered.
    pub fn registration(&self, rank: usize) -> Option<&Registration> {
        self.workers.get(rank)
    }

    /// The rank of the local worker process `pid`, if it registered.
    pub fn rank_of_pid(&self, pid: u32) -> Option<usize> {
        self.workers.iter().position(|w| w.pid == pid && pid != 0)
    }

    /// Rank `rank` is lost (`why`): a worker that registers takes its place, if a restart
    /// is left and no checkpoint is under way (its fingerprint would be missing). Otherwise
    /// says why the run cannot go on.
    pub fn lose(&mut self, rank: usize, why: &str) -> Result<(), String> {
        if self.fingerprints.iter().any(Option::is_some) {
            return Err(format!(
                "{why}, during a checkpoint: no restart there (--resume continues from the last \
                 checkpoint)"
            ));
        }
        self.recovery
            .lose(rank, self.world)
            .map_err(|no| format!("{why} ({no})"))?;
        self.workers[rank].lost = true;
        Ok(())
    }

    /// Whether a lost rank waits for a worker to register in its place.
    pub fn has_lost_rank(&self) -> bool {
        self.workers.iter().any(|w| w.lost)
    }

    /// Rank `rank`'s ring of `generation` failed with the rank at `point`.
    pub fn survive(&mut self, rank: usize, generation: u32, point: Point) {
        self.recovery.survive(rank, self.world, generation, point);
        self.provide_teacher();
    }

    /// Once a ring is re-formed: the epoch's teacher, for a replacement that starts inside it.
    fn provide_teacher(&mut self) {
        let generation = self.recovery.generation();
        let key = BlobKey::at(BlobKind::RecoveryTeacher, generation, 0);
        if let (Some(_), Some(teacher)) = (self.recovery.reformed(generation), &self.teacher) {
            self.blobs.entry(key).or_insert_with(|| teacher.clone());
        }
    }

    /// The re-forming after the ring of `generation`, once every rank is back.
    pub fn reformed_after(&self, generation: u32) -> Option<Reformed> {
        self.recovery.reformed_after(generation).cloned()
    }

    /// Every worker's ring address in rank order, once all have registered.
    pub fn peers(&self) -> Option<Vec<String>> {
        (self.workers.len() == self.world).then(|| {
            self.workers
                .iter()
                .map(|w| w.peer_address.clone())
                .collect()
        })
    }

    /// The rank a call speaks for, if it is registered and the call carries its credential.
    pub fn caller(&self, metadata: &MetadataMap, rank: u32) -> Result<usize, StateError> {
        let index = rank as usize;
        if index >= self.workers.len() {
            return Err(StateError::UnknownRank(rank));
        }
        self.credentials.check(metadata, index)?;
        Ok(index)
    }

    /// The rank whose credential a call that names no rank carries.
    pub fn holder(&self, metadata: &MetadataMap) -> Result<usize, StateError> {
        self.credentials.holder(metadata)
    }

    pub fn mark_ready(&mut self, rank: usize, request: ReadyRequest) {
        self.ready[rank] = Some(request);
    }

    /// The epoch's length in optimiser steps once every worker is ready (`None` before):
    /// the workers must agree on what they hold, and the split must fill one step.
    pub fn plan(&mut self, config: &TrainConfig) -> Option<Result<u64, StateError>> {
        let ready: Vec<&ReadyRequest> = self
            .ready
            .iter()
            .map(Option::as_ref)
            .collect::<Option<_>>()?;
        let result = agree(&ready).and_then(|samples| {
            let per_rank = samples as usize / self.world;
            let batches = per_rank / config.grad_accum / config.batch_size;
            let steps = config
                .steps_per_epoch
                .map_or(batches, |cap| cap.min(batches));
            if steps == 0 {
                return Err(StateError::TooFewSamples {
                    samples,
                    workers: self.world,
                    grad_accum: config.grad_accum,
                    batch_size: config.batch_size,
                });
            }
            self.num_samples = samples;
            self.steps_per_epoch = Some(steps as u64);
            self.model_size = Some(ModelSize {
                parameters: ready[0].num_parameters,
                statistics: ready[0].num_bn_stats,
            });
            Ok(steps as u64)
        });
        Some(result)
    }

    pub fn steps_per_epoch(&self) -> Option<u64> {
        self.steps_per_epoch
    }

    /// Whether `rank` may upload `len` bytes as `key`: rank 0 alone, once every worker is
    /// ready, each blob once (the initial weights of a fresh run, the weights and optimizer
    /// state of the epoch in progress), no larger than the model needs.
    pub fn admit_upload(&self, rank: usize, key: BlobKey, len: u64) -> Result<(), StateError> {
        let blob = key.describe();
        let refused = |why: String| StateError::UploadRefused {
            blob: key.describe(),
            why,
        };
        let recovery = matches!(
            key.kind,
            BlobKind::RecoveryWeights | BlobKind::RecoveryOptimizer
        );
        let donor = self.recovery.reformed(key.epoch).map(|r| r.donor);
        if recovery && donor != Some(rank) {
            return Err(refused(format!(
                "rank {rank} is not the donor of ring generation {}",
                key.epoch
            )));
        }
        if rank != 0 && !recovery {
            return Err(StateError::NotUploader { rank, blob });
        }
        let Some(size) = self.model_size else {
            return Err(refused("not before every worker is ready".into()));
        };
        let in_progress = self.epoch_in_progress();
        let of_the_epoch = key.epoch == in_progress && self.epochs.contains(&key.epoch);
        let initial = BlobKey::initial(key.kind) == key;
        match key.kind {
            BlobKind::InitialWeights | BlobKind::InitialOptimizer | BlobKind::InitialTeacher
                if self.resume =>
            {
                return Err(refused("a resumed run starts from its checkpoint".into()));
            }
            BlobKind::InitialOptimizer | BlobKind::InitialTeacher => {
                return Err(refused("a fresh run starts without one".into()));
            }
            BlobKind::InitialWeights if initial => {}
            BlobKind::RecoveryWeights | BlobKind::RecoveryOptimizer => {}
            BlobKind::CheckpointWeights | BlobKind::CheckpointOptimizer if of_the_epoch => {
                if let Err(why) = self.next_checkpoint_step(key.step) {
                    return Err(refused(why));
                }
            }
            _ => return Err(refused(format!("the run is in epoch {}", in_progress + 1))),
        }
        if self.blobs.contains_key(&key) {
            return Err(refused("it is uploaded already".into()));
        }
        let cap = size.max_blob_bytes(key.kind);
        if len > cap {
            return Err(StateError::TooLarge {
                blob,
                len,
                cap,
                size,
            });
        }
        Ok(())
    }

    /// Stores an upload [`admit_upload`](Self::admit_upload) still admits.
    pub fn put_blob(&mut self, rank: usize, key: BlobKey, data: Bytes) -> Result<(), StateError> {
        self.admit_upload(rank, key, data.len() as u64)?;
        self.blobs.insert(key, data);
        Ok(())
    }

    /// The blob `key` once it may be served (`None` until then): the initial weights, the
    /// initial optimizer state and teacher of a resumed run, and an epoch's weights at its
    /// end (the next epoch's teacher) once its checkpoint is written, so never bytes the
    /// replicas did not agree on.
    pub fn download(&self, key: BlobKey) -> Option<Result<Bytes, StateError>> {
        let initial = BlobKey::initial(key.kind) == key;
        let epoch_end = Some(key.step) == self.steps_per_epoch;
        let served = match key.kind {
            BlobKind::InitialWeights => initial,
            BlobKind::InitialOptimizer => self.resume && initial,
            // Only a resume inside an epoch has a teacher of its own.
            BlobKind::InitialTeacher => self.resume && initial && self.start.step > 0,
            BlobKind::CheckpointWeights => self.epochs.contains(&key.epoch) && epoch_end,
            BlobKind::RecoveryWeights | BlobKind::RecoveryOptimizer => {
                self.recovery.reformed(key.epoch).is_some()
            }
            BlobKind::RecoveryTeacher => {
                let key = BlobKey::at(BlobKind::RecoveryTeacher, key.epoch, 0);
                return Some(
                    self.blobs
                        .get(&key)
                        .cloned()
                        .ok_or_else(|| StateError::NotServed(key.describe())),
                );
            }
            BlobKind::CheckpointOptimizer | BlobKind::Unspecified => false,
        };
        if !served {
            return Some(Err(StateError::NotServed(key.describe())));
        }
        let written = Mark::epoch_start(key.epoch as usize + 1);
        if key.kind == BlobKind::CheckpointWeights && !self.is_checkpointed(written) {
            return None;
        }
        let of_a_ring = matches!(
            key.kind,
            BlobKind::RecoveryWeights | BlobKind::RecoveryOptimizer
        );
        match self.blobs.get(&key) {
            Some(data) => Some(Ok(data.clone())),
            // Once a checkpoint is written only its weights stay: the rest never comes back.
            // A re-formed ring's blobs come later, from its donor.
            None if !of_a_ring && self.checkpointed.is_some() => {
                Some(Err(StateError::NotServed(key.describe())))
            }
            None => None,
        }
    }

    /// The epoch whose checkpoints the replicas are to agree on next, 0-based.
    fn epoch_in_progress(&self) -> u32 {
        self.last_agreed().epoch as u32
    }

    /// The newest point the replicas agreed on, or where this start began.
    fn last_agreed(&self) -> Mark {
        self.agreed.unwrap_or(self.start)
    }

    /// Whether the epoch in progress may be checkpointed after its `step`-th step: one after
    /// the last agreed on, up to the epoch's end. Says why not.
    fn next_checkpoint_step(&self, step: u64) -> Result<(), String> {
        let after = self.last_agreed().step;
        let Some(steps_per_epoch) = self.steps_per_epoch else {
            return Err("not before every worker is ready".into());
        };
        if step <= after || step > steps_per_epoch {
            return Err(format!(
                "step {step} is not after step {after} and within the epoch's {steps_per_epoch}"
            ));
        }
        Ok(())
    }

    /// The point after `step` steps of `epoch` (the next epoch's start after its last).
    pub fn mark_of(&self, epoch: u32, step: u64) -> Mark {
        match Some(step) == self.steps_per_epoch {
            true => Mark::epoch_start(epoch as usize + 1),
            false => Mark {
                epoch: epoch as usize,
                step,
            },
        }
    }

    pub fn tally(&mut self, report: &StepReport) {
        self.tally.add(report);
    }

    /// Records the validation figures and pictures of the epoch under way, as rank 0
    /// reported them.
    pub fn validated(&mut self, figures: &HashMap<String, f64>, pictures: Vec<proto::Picture>) {
        self.tally.set_validation(figures, pictures);
    }

    /// Refuses a checkpoint that is not of the epoch in progress, not after the last one, or
    /// whose digest is not one.
    pub fn check_checkpoint(
        &self,
        rank: usize,
        request: &CheckpointRequest,
    ) -> Result<(), StateError> {
        let expected = self.epoch_in_progress();
        if request.epoch != expected {
            return Err(StateError::WrongEpoch {
                rank,
                epoch: u64::from(request.epoch) + 1,
                expected: u64::from(expected) + 1,
            });
        }
        if self.next_checkpoint_step(request.step).is_err() {
            return Err(StateError::WrongStep {
                rank,
                step: request.step,
                after: self.last_agreed().step,
                steps_per_epoch: self.steps_per_epoch.unwrap_or(0),
            });
        }
        let digest = &request.weights_sha256;
        let hex = |b: u8| b.is_ascii_digit() || (b'a'..=b'f').contains(&b);
        if digest.len() != 64 || !digest.bytes().all(hex) {
            return Err(StateError::MalformedDigest(rank));
        }
        Ok(())
    }

    /// Records `rank`'s fingerprint at a checkpoint of `epoch` (the one in progress, as
    /// [`check_checkpoint`](Self::check_checkpoint) checked). When it is the last to arrive, the
    /// fingerprints must agree and rank 0's uploads be there; what the checkpoint needs is
    /// then handed over, at an epoch's end its tally too (`Ok(None)` while ranks are missing).
    pub fn agree_checkpoint(
        &mut self,
        rank: usize,
        epoch: u32,
        fingerprint: Fingerprint,
    ) -> Result<Option<Agreed>, StateError> {
        self.fingerprints[rank] = Some(fingerprint);
        let Some(all) = self
            .fingerprints
            .iter()
            .cloned()
            .collect::<Option<Vec<_>>>()
        else {
            return Ok(None);
        };
        self.fingerprints = vec![None; self.world];
        let step = all[0].step;
        let mark = self.mark_of(epoch, step);
        self.agreed = Some(mark);
        if all.iter().any(|f| *f != all[0]) {
            let listing: Vec<String> = all
                .iter()
                .enumerate()
                .map(|(r, f)| format!("rank {r}: {}", f.describe()))
                .collect();
            return Err(StateError::Diverged {
                epoch: epoch + 1,
                listing: listing.join(", "),
            });
        }
        let weights = self
            .blobs
            .get(&BlobKey::at(BlobKind::CheckpointWeights, epoch, step));
        let optimizer = self
            .blobs
            .get(&BlobKey::at(BlobKind::CheckpointOptimizer, epoch, step));
        let (Some(weights), Some(optimizer)) = (weights.cloned(), optimizer.cloned()) else {
            return Err(StateError::MissingUpload(epoch + 1));
        };
        let at_end = mark.step == 0;
        let (summary, pictures, teacher) = if at_end {
            let mut tally = std::mem::take(&mut self.tally);
            (tally.summary(), std::mem::take(&mut tally.pictures), None)
        } else {
            (self.tally.summary(), Vec::new(), self.teacher.clone())
        };
        let Fingerprint { hash, sha256, .. } = all.into_iter().next().expect("a world of ranks");
        Ok(Some(Agreed {
            mark,
            epoch,
            step,
            weights_hash: hash,
            weights_sha256: sha256,
            weights,
            optimizer,
            teacher,
            summary,
            pictures,
            num_samples: self.num_samples,
        }))
    }

    /// The checkpoint of `agreed` is on disk: its waiters may go on, and its blobs leave
    /// memory, but for an epoch's weights at its end: the next epoch's teacher.
    pub fn checkpoint_written(&mut self, agreed: &Agreed) {
        self.checkpointed = Some(agreed.mark);
        if agreed.mark.step == 0 {
            let teacher = BlobKey::at(BlobKind::CheckpointWeights, agreed.epoch, agreed.step);
            self.blobs.retain(|key, _| *key == teacher);
            self.teacher = Some(agreed.weights.clone());
        } else {
            let of = |kind| BlobKey::at(kind, agreed.epoch, agreed.step);
            self.blobs.remove(&of(BlobKind::CheckpointWeights));
            self.blobs.remove(&of(BlobKind::CheckpointOptimizer));
        }
    }

    /// The newest checkpoint this start of the run wrote.
    pub fn checkpointed(&self) -> Option<Mark> {
        self.checkpointed
    }

    pub fn is_checkpointed(&self, mark: Mark) -> bool {
        self.checkpointed >= Some(mark)
    }

    /// A heartbeat from `rank` at `progress`, received `now`; answers why the run stopped,
    /// if it did.
    pub fn heartbeat(&mut self, rank: usize, progress: Progress, now: Instant) -> Option<String> {
        let worker = &mut self.workers[rank];
        worker.last_seen = now;
        if worker.progress != Some(progress) {
            worker.progress = Some(progress);
            worker.moved = now;
        }
        self.stopped.clone()
    }

    pub fn finish(&mut self, rank: usize) {
        self.finished[rank] = true;
    }

    pub fn all_finished(&self) -> bool {
        self.finished.iter().all(|f| *f)
    }

    /// Stops the run; the first reason is the one kept. Returns whether this call stopped it.
    pub fn stop(&mut self, reason: String) -> bool {
        if self.stopped.is_some() {
            return false;
        }
        self.stopped = Some(reason);
        true
    }

    /// Why the run stopped, if it did.
    pub fn stopped(&self) -> Option<&str> {
        self.stopped.as_deref()
    }

    /// The ranks of the unfinished workers silent at `now` for longer than `timeout`, and
    /// their process ids; none before every worker has registered.
    pub fn silent_ranks(&self, timeout: Duration, now: Instant) -> Vec<(usize, u32)> {
        if self.workers.len() < self.world {
            return Vec::new();
        }
        let silent = |w: &Registration| now.saturating_duration_since(w.last_seen) > timeout;
        self.workers
            .iter()
            .enumerate()
            .filter(|(rank, w)| !self.finished[*rank] && !w.lost && silent(w))
            .map(|(rank, w)| (rank, w.pid))
            .collect()
    }

    /// Unfinished workers silent at `now` for longer than `timeout`, as a message; none
    /// before every worker has registered.
    pub fn silent_workers(&self, timeout: Duration, now: Instant) -> Option<String> {
        let silent = self.watched(|w| now.saturating_duration_since(w.last_seen) > timeout);
        (!silent.is_empty()).then(|| {
            format!(
                "no heartbeat for {} s from {}",
                timeout.as_secs(),
                silent.join(", ")
            )
        })
    }

    /// Unfinished workers training at `now` in the step where they were longer than
    /// `bound` ago, as a message. Only training counts: before it a worker builds its
    /// networks, and at an epoch's end it waits for the others.
    pub fn stalled_workers(&self, bound: Duration, now: Instant) -> Option<String> {
        let stalled = self.watched(|w| match w.progress {
            Some(p) if p.phase == Phase::Training => now.saturating_duration_since(w.moved) > bound,
            _ => false,
        });
        (!stalled.is_empty()).then(|| {
            format!(
                "no progress for {} s (heartbeats arrive, the step does not change) from {}: \
                 is its step hung?",
                bound.as_secs(),
                stalled.join(", ")
            )
        })
    }

    /// Each unfinished worker for which `lost` holds, described, once all have registered.
    fn watched(&self, lost: impl Fn(&Registration) -> bool) -> Vec<String> {
        if self.workers.len() < self.world {
            return Vec::new();
        }
        self.workers
            .iter()
            .enumerate()
            .filter(|(rank, w)| !self.finished[*rank] && !w.lost && lost(w))
            .map(|(rank, w)| match w.progress {
                Some(p) if p.phase == Phase::Training => format!(
                    "{} in step {} of epoch {}",
                    w.describe(rank),
                    p.step + 1,
                    p.epoch + 1
                ),
                _ => w.describe(rank),
            })
            .collect()
    }
}

/// The number of training samples every ready worker holds, if they agree on it and on the
/// model's sizes.
fn agree(ready: &[&ReadyRequest]) -> Result<u64, StateError> {
    type Field = fn(&ReadyRequest) -> u64;
    let fields: [(&str, Field); 3] = [
        ("training samples", |r| r.num_samples),
        ("parameters", |r| r.num_parameters),
        ("BatchNorm statistics", |r| r.num_bn_stats),
    ];
    let first = ready[0];
    for (what, field) in fields {
        if ready.iter().any(|r| field(r) != field(first)) {
            let listing: Vec<String> = ready
                .iter()
                .map(|r| format!("rank {}: {}", r.rank, field(r)))
                .collect();
            return Err(StateError::Disagree {
                what,
                listing: listing.join(", "),
            });
        }
    }
    Ok(first.num_samples)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn config(batch_size: usize, steps: Option<usize>) -> TrainConfig {
        let mut config = TrainConfig::baseline("d".into(), "s".into());
        config.workers = 2;
        config.grad_accum = 1;
        config.batch_size = batch_size;
        config.steps_per_epoch = steps;
        config
    }

    fn ready(rank: u32, num_samples: u64) -> ReadyRequest {
        ReadyRequest {
            rank,
            num_samples,
            num_parameters: 10,
            num_bn_stats: 4,
        }
    }

    /// A fresh run of two workers and three epochs.
    fn fresh() -> RunState {
        RunState::new(2, 0..3, None, 0)
    }

    fn rank_of(registered: Result<(usize, Credential), StateError>) -> Result<usize, StateError> {
        registered.map(|(rank, _)| rank)
    }

    /// Two workers registered and ready with `samples` each.
    fn two_ready(samples: [u64; 2]) -> RunState {
        let mut state = fresh();
        for (rank, n) in samples.into_iter().enumerate() {
            assert_eq!(
                rank_of(state.register(&format!("w{rank}:1"), "host")),
                Ok(rank)
            );
            state.mark_ready(rank, ready(rank as u32, n));
        }
        state
    }

    /// The steps of [`two_planned`]'s epochs.
    const STEPS: u64 = 5;

    /// Two workers that agreed on an epoch of 20 samples, 10 each in batches of 2.
    fn two_planned() -> RunState {
        let mut state = two_ready([20, 20]);
        state.plan(&config(2, None)).unwrap().unwrap();
        state
    }

    fn carrying(credential: &Credential) -> MetadataMap {
        let mut metadata = MetadataMap::new();
        credential.attach_to(&mut metadata);
        metadata
    }

    #[test]
    fn ranks_follow_registration_and_the_run_fills_up() {
        let mut state = fresh();
        let (zero, first) = state.register("a:1", "ha").unwrap();
        assert_eq!(zero, 0);
        assert_eq!(state.peers(), None);
        let (one, second) = state.register("b:1", "hb").unwrap();
        assert_eq!(one, 1);
        assert_ne!(first, second);
        assert_eq!(
            rank_of(state.register("c:1", "hc")),
            Err(StateError::Full(2))
        );
        assert_eq!(state.peers().unwrap(), ["a:1", "b:1"]);
        assert_eq!(state.caller(&carrying(&second), 1), Ok(1));
        assert_eq!(state.holder(&carrying(&second)), Ok(1));
        assert_eq!(
            state.caller(&carrying(&first), 1),
            Err(StateError::WrongCredential(Some(1)))
        );
        assert_eq!(
            state.caller(&carrying(&first), 2),
            Err(StateError::UnknownRank(2))
        );
    }

    #[test]
    fn the_plan_waits_for_every_worker_then_splits_the_samples() {
        let mut state = fresh();
        state.register("a:1", "h").unwrap();
        state.mark_ready(0, ready(0, 20));
        assert_eq!(state.plan(&config(2, None)), None);
        let mut state = two_ready([20, 20]);
        // 20 samples over two workers in batches of 2: 5 steps, or the cap.
        assert_eq!(state.plan(&config(2, None)), Some(Ok(5)));
        assert_eq!(state.plan(&config(2, Some(3))), Some(Ok(3)));
        assert_eq!(state.steps_per_epoch(), Some(3));
    }

    #[test]
    fn the_plan_refuses_disagreeing_workers_and_too_small_splits() {
        let Some(Err(StateError::Disagree { what, listing })) =
            two_ready([20, 21]).plan(&config(2, None))
        else {
            panic!("the workers disagree")
        };
        assert_eq!(what, "training samples");
        assert_eq!(listing, "rank 0: 20, rank 1: 21");
        let err = two_ready([3, 3])
            .plan(&config(2, None))
            .unwrap()
            .unwrap_err();
        assert!(
            matches!(err, StateError::TooFewSamples { samples: 3, .. }),
            "{err}"
        );
    }

    /// A fingerprint at an epoch's end.
    fn fingerprint(hash: u64) -> Fingerprint {
        Fingerprint {
            step: STEPS,
            hash,
            sha256: format!("{hash:064x}"),
        }
    }

    fn checkpoint_request(epoch: u32, hash: u64) -> CheckpointRequest {
        CheckpointRequest {
            rank: 0,
            epoch,
            step: STEPS,
            weights_hash: hash,
            weights_sha256: fingerprint(hash).sha256,
            ..Default::default()
        }
    }

    /// Rank 0's uploads at the end of `epoch`.
    fn upload_epoch(state: &mut RunState, epoch: u32) {
        upload_at(state, epoch, STEPS);
    }

    /// Rank 0's uploads after `step` steps of `epoch`.
    fn upload_at(state: &mut RunState, epoch: u32, step: u64) {
        let weights = BlobKey::at(BlobKind::CheckpointWeights, epoch, step);
        state
            .put_blob(0, weights, Bytes::from_static(b"w"))
            .unwrap();
        let optimizer = BlobKey::at(BlobKind::CheckpointOptimizer, epoch, step);
        state
            .put_blob(0, optimizer, Bytes::from_static(b"o"))
            .unwrap();
    }

    #[test]
    fn an_epoch_ends_when_every_fingerprint_agrees_and_the_upload_is_there() {
        let mut state = two_planned();
        upload_epoch(&mut state, 0);
        state.tally(&StepReport::default());
        assert!(
            state
                .agree_checkpoint(1, 0, fingerprint(7))
                .unwrap()
                .is_none()
        );
        let agreed = state
            .agree_checkpoint(0, 0, fingerprint(7))
            .unwrap()
            .unwrap();
        assert_eq!((agreed.weights_hash, &agreed.weights[..]), (7, &b"w"[..]));
        assert_eq!(agreed.weights_sha256, fingerprint(7).sha256);
        assert_eq!(agreed.summary.images, 0);
        assert_eq!(agreed.mark, Mark::epoch_start(1));
        // The agreed epoch is over: its end is not taken twice; the next one's is.
        let again = state.check_checkpoint(1, &checkpoint_request(0, 7));
        assert!(matches!(
            again,
            Err(StateError::WrongEpoch {
                epoch: 1,
                expected: 2,
                ..
            })
        ));
        assert_eq!(state.check_checkpoint(1, &checkpoint_request(1, 7)), Ok(()));
        // Its weights are served once the checkpoint is written, never before.
        let teacher = BlobKey::at(BlobKind::CheckpointWeights, 0, STEPS);
        assert!(state.download(teacher).is_none());
        state.checkpoint_written(&agreed);
        assert!(state.is_checkpointed(Mark::epoch_start(1)));
        // The teacher of the next epoch stays; the optimizer state goes.
        assert_eq!(state.download(teacher), Some(Ok(Bytes::from_static(b"w"))));
        let optimizer = BlobKey::at(BlobKind::CheckpointOptimizer, 0, STEPS);
        assert!(!state.blobs.contains_key(&optimizer));
    }

    #[test]
    fn diverged_replicas_and_a_missing_upload_end_the_epoch_in_error() {
        let mut state = two_planned();
        state.agree_checkpoint(0, 0, fingerprint(1)).unwrap();
        let err = state.agree_checkpoint(1, 0, fingerprint(2)).unwrap_err();
        assert_eq!(
            err.to_string(),
            "the replicas diverged: their weights differ in epoch 1 \
             (rank 0: 0000000000000001 sha256 0000000000000000.. after step 5, \
             rank 1: 0000000000000002 sha256 0000000000000000.. after step 5)"
        );
        state.agree_checkpoint(0, 1, fingerprint(5)).unwrap();
        assert_eq!(
            state.agree_checkpoint(1, 1, fingerprint(5)).unwrap_err(),
            StateError::MissingUpload(2)
        );
    }

    #[test]
    fn an_epoch_end_names_the_epoch_in_progress_and_a_digest() {
        let state = two_planned();
        assert_eq!(state.check_checkpoint(1, &checkpoint_request(0, 3)), Ok(()));
        assert_eq!(
            state.check_checkpoint(1, &checkpoint_request(u32::MAX, 3)),
            Err(StateError::WrongEpoch {
                rank: 1,
                epoch: 1 << 32,
                expected: 1
            })
        );
        for digest in ["", "ABCD", &"0".repeat(63), &"g".repeat(64)] {
            let request = CheckpointRequest {
                weights_sha256: digest.to_string(),
                ..checkpoint_request(0, 3)
            };
            assert_eq!(
                state.check_checkpoint(1, &request),
                Err(StateError::MalformedDigest(1)),
                "{digest}"
            );
        }
    }

    #[test]
    fn the_first_stop_reason_is_kept_and_heartbeats_hear_it() {
        let mut state = two_ready([20, 20]);
        let later = at(Instant::now());
        assert_eq!(state.heartbeat(0, training(0, 0), later(0)), None);
        assert!(state.stop("first".into()));
        assert!(!state.stop("second".into()));
        assert_eq!(state.stopped(), Some("first"));
        let heard = state.heartbeat(1, training(0, 0), later(0));
        assert_eq!(heard.as_deref(), Some("first"));
    }

    fn training(epoch: u32, step: u64) -> Progress {
        Progress {
            phase: Phase::Training,
            epoch,
            step,
        }
    }

    /// A clock for a test from now, after its registrations: `at(t0)(s)` is `s` seconds on.
    fn at(t0: Instant) -> impl Fn(u64) -> Instant {
        move |seconds| t0 + Duration::from_secs(seconds)
    }

    #[test]
    fn silent_workers_are_named_until_they_finish() {
        let mut state = two_ready([20, 20]);
        let later = at(Instant::now());
        let minute = Duration::from_secs(60);
        assert_eq!(state.silent_workers(minute, later(30)), None);
        let silent = state.silent_workers(minute, later(61)).unwrap();
        assert_eq!(
            silent,
            "no heartbeat for 60 s from rank 0 (host at w0:1), rank 1 (host at w1:1)"
        );
        state.heartbeat(1, training(0, 2), later(50));
        let silent = state.silent_workers(minute, later(61)).unwrap();
        assert_eq!(silent, "no heartbeat for 60 s from rank 0 (host at w0:1)");
        state.finish(0);
        state.finish(1);
        assert!(state.all_finished());
        assert_eq!(state.silent_workers(minute, later(200)), None);
    }

    #[test]
    fn silence_counts_only_once_every_worker_has_registered() {
        let mut state = fresh();
        state.register("a:1", "h").unwrap();
        // Rank 0 waits for rank 1 without heartbeating: a late joiner is no failure.
        let minute = Duration::from_secs(60);
        assert_eq!(state.silent_workers(minute, at(Instant::now())(500)), None);
        std::thread::sleep(Duration::from_millis(20));
        state.register("b:1", "h").unwrap();
        // Both clocks start with the second registration, not rank 0's.
        let later = at(Instant::now());
        let just_before = later(60) - Duration::from_millis(10);
        assert_eq!(state.silent_workers(minute, just_before), None);
        assert!(state.silent_workers(minute, later(61)).is_some());
    }

    #[test]
    fn a_training_worker_whose_step_does_not_move_is_stalled() {
        let mut state = two_ready([20, 20]);
        let later = at(Instant::now());
        let bound = Duration::from_secs(600);
        state.heartbeat(0, training(1, 3), later(0));
        state.heartbeat(1, training(1, 3), later(0));
        assert_eq!(state.stalled_workers(bound, later(300)), None);
        // Heartbeats that keep arriving from the same step do not count as progress ...
        state.heartbeat(0, training(1, 3), later(500));
        // ... a new step does.
        state.heartbeat(1, training(1, 4), later(500));
        assert_eq!(
            state.stalled_workers(bound, later(601)).unwrap(),
            "no progress for 600 s (heartbeats arrive, the step does not change) from \
             rank 0 (host at w0:1) in step 4 of epoch 2: is its step hung?"
        );
        // Waiting at an epoch's end for the others, or starting, is no stall however long.
        for phase in [Phase::Checkpointing, Phase::Starting] {
            let progress = Progress {
                phase,
                epoch: 1,
                step: 3,
            };
            state.heartbeat(0, progress, later(700));
            state.heartbeat(1, progress, later(700));
            assert_eq!(state.stalled_workers(bound, later(5000)), None);
        }
        // Training again, from the moment it began.
        state.heartbeat(0, training(2, 0), later(800));
        assert_eq!(state.stalled_workers(bound, later(1400)), None);
        assert!(state.stalled_workers(bound, later(1401)).is_some());
        state.finish(0);
        assert_eq!(state.stalled_workers(bound, later(1401)), None);
    }

    #[test]
    fn only_rank_0_uploads_each_blob_once_and_no_larger_than_the_model_needs() {
        let initial = BlobKey::initial(BlobKind::InitialWeights);
        let mut state = two_ready([20, 20]);
        let early = state.admit_upload(0, initial, 1).unwrap_err().to_string();
        assert!(
            early.ends_with("not before every worker is ready"),
            "{early}"
        );
        state.plan(&config(2, None)).unwrap().unwrap();
        // 10 parameters and 4 statistics (see `ready`): 56 bytes of weights, 80 of moments.
        let size = ModelSize {
            parameters: 10,
            statistics: 4,
        };
        assert_eq!(
            size.max_blob_bytes(BlobKind::CheckpointWeights),
            56 + BLOB_SLACK_BYTES
        );
        assert_eq!(
            size.max_blob_bytes(BlobKind::CheckpointOptimizer),
            80 + BLOB_SLACK_BYTES
        );
        assert_eq!(
            state.admit_upload(1, initial, 1),
            Err(StateError::NotUploader {
                rank: 1,
                blob: "initial_weights (epoch 0)".into()
            })
        );
        let cap = 56 + BLOB_SLACK_BYTES;
        assert_eq!(state.admit_upload(0, initial, cap), Ok(()));
        let large = state.admit_upload(0, initial, cap + 1).unwrap_err();
        assert!(
            matches!(large, StateError::TooLarge { cap: c, .. } if c == cap),
            "{large}"
        );
        state
            .put_blob(0, initial, Bytes::from_static(b"i"))
            .unwrap();
        let twice = state.admit_upload(0, initial, 1).unwrap_err().to_string();
        assert!(twice.ends_with("it is uploaded already"), "{twice}");
        // Epoch blobs of the epoch in progress only; the initial optimizer state never.
        let epoch = |kind, epoch| BlobKey::at(kind, epoch, STEPS);
        assert_eq!(
            state.admit_upload(0, epoch(BlobKind::CheckpointWeights, 0), 1),
            Ok(())
        );
        for refused in [
            epoch(BlobKind::CheckpointWeights, 1),
            epoch(BlobKind::CheckpointOptimizer, u32::MAX),
            epoch(BlobKind::InitialWeights, 1),
        ] {
            let err = state.admit_upload(0, refused, 1).unwrap_err().to_string();
            assert!(err.ends_with("the run is in epoch 1"), "{err}");
        }
        let optimizer = state.admit_upload(0, epoch(BlobKind::InitialOptimizer, 0), 1);
        let optimizer = optimizer.unwrap_err().to_string();
        assert!(
            optimizer.ends_with("a fresh run starts without one"),
            "{optimizer}"
        );
        // Past the last epoch nothing is taken.
        for last in 0..3 {
            upload_epoch(&mut state, last);
            state.agree_checkpoint(0, last, fingerprint(1)).unwrap();
            state
                .agree_checkpoint(1, last, fingerprint(1))
                .unwrap()
                .unwrap();
        }
        let err = state.admit_upload(0, epoch(BlobKind::CheckpointWeights, 3), 1);
        assert!(
            matches!(err, Err(StateError::UploadRefused { .. })),
            "{err:?}"
        );
        let resumed = RunState::new(2, 1..3, Some(resumed_at(0)), 0);
        assert!(matches!(
            resumed.admit_upload(0, initial, 1),
            Err(StateError::UploadRefused { .. })
        ));
        let unspecified = BlobId::default();
        assert_eq!(
            BlobKey::from_wire(&unspecified),
            Err(StateError::NoBlobKind)
        );
    }

    #[test]
    fn only_blobs_that_exist_or_will_are_waited_for() {
        let mut state = two_planned();
        let key = |kind, epoch| BlobKey::at(kind, epoch, STEPS);
        let initial = BlobKey::initial(BlobKind::InitialWeights);
        assert_eq!(state.download(initial), None);
        state
            .put_blob(0, initial, Bytes::from_static(b"i"))
            .unwrap();
        assert_eq!(state.download(initial), Some(Ok(Bytes::from_static(b"i"))));
        for never in [
            BlobKey::initial(BlobKind::InitialOptimizer),
            BlobKey::initial(BlobKind::InitialTeacher),
            key(BlobKind::CheckpointOptimizer, 0),
            key(BlobKind::CheckpointWeights, 3),
            key(BlobKind::InitialWeights, 1),
        ] {
            assert!(matches!(
                state.download(never),
                Some(Err(StateError::NotServed(_)))
            ));
        }
        // What a written checkpoint let go of is not waited for.
        upload_epoch(&mut state, 0);
        state.agree_checkpoint(0, 0, fingerprint(1)).unwrap();
        let agreed = state
            .agree_checkpoint(1, 0, fingerprint(1))
            .unwrap()
            .unwrap();
        state.checkpoint_written(&agreed);
        assert!(matches!(
            state.download(initial),
            Some(Err(StateError::NotServed(_)))
        ));
    }

    /// A resumed run's blobs, `step` steps into its first epoch.
    fn resumed_at(step: u64) -> Initial {
        Initial {
            weights: Bytes::from_static(b"student"),
            optimizer: Bytes::from_static(b"moments"),
            teacher: (step > 0).then(|| Bytes::from_static(b"teacher")),
            step,
        }
    }

    /// Checkpoints inside an epoch come after the last one agreed, up to the epoch's end;
    /// each carries the epoch's teacher, none is anyone's teacher, and the run stays in the
    /// epoch until its end.
    #[test]
    fn checkpoints_inside_an_epoch_follow_each_other_up_to_its_end() {
        let mut state = two_planned();
        let at = |epoch, step| CheckpointRequest {
            step,
            ..checkpoint_request(epoch, 3)
        };
        assert_eq!(state.check_checkpoint(1, &at(0, 2)), Ok(()));
        let fingerprint_at = |step| Fingerprint {
            step,
            ..fingerprint(3)
        };
        upload_at(&mut state, 0, 2);
        state.agree_checkpoint(0, 0, fingerprint_at(2)).unwrap();
        let agreed = state
            .agree_checkpoint(1, 0, fingerprint_at(2))
            .unwrap()
            .unwrap();
        assert_eq!(agreed.mark, Mark { epoch: 0, step: 2 });
        assert_eq!(agreed.teacher, None, "epoch 1 has no teacher");
        state.checkpoint_written(&agreed);
        assert!(state.is_checkpointed(Mark { epoch: 0, step: 2 }));
        assert!(!state.is_checkpointed(Mark::epoch_start(1)));
        for refused in [at(0, 2), at(0, 1), at(0, STEPS + 1), at(1, 3)] {
            assert!(
                state.check_checkpoint(0, &refused).is_err(),
                "{:?}",
                (refused.epoch, refused.step)
            );
        }
        let inside = BlobKey::at(BlobKind::CheckpointWeights, 0, 2);
        assert!(matches!(
            state.download(inside),
            Some(Err(StateError::NotServed(_)))
        ));
        assert_eq!(
            state.check_checkpoint(1, &at(0, 3)),
            Ok(()),
            "the next step may checkpoint"
        );
        // Its end, then a checkpoint inside the next epoch with the first one's weights as
        // teacher.
        upload_epoch(&mut state, 0);
        state.agree_checkpoint(0, 0, fingerprint(4)).unwrap();
        let end = state
            .agree_checkpoint(1, 0, fingerprint(4))
            .unwrap()
            .unwrap();
        state.checkpoint_written(&end);
        upload_at(&mut state, 1, 1);
        state.agree_checkpoint(0, 1, fingerprint_at(1)).unwrap();
        let next = state
            .agree_checkpoint(1, 1, fingerprint_at(1))
            .unwrap()
            .unwrap();
        assert_eq!(next.mark, Mark { epoch: 1, step: 1 });
        assert_eq!(next.teacher, Some(Bytes::from_static(b"w")));
    }

    /// A run resumed inside an epoch serves the checkpoint's teacher and takes checkpoints
    /// after its steps only; one resumed at an epoch's start has its weights as teacher.
    #[test]
    fn a_run_resumed_inside_an_epoch_goes_on_after_its_steps_with_its_teacher() {
        let mut state = RunState::new(2, 1..3, Some(resumed_at(3)), 0);
        for rank in 0..2 {
            state.register(&format!("w{rank}:1"), "host").unwrap();
            state.mark_ready(rank, ready(rank as u32, 20));
        }
        state.plan(&config(2, None)).unwrap().unwrap();
        let teacher = BlobKey::initial(BlobKind::InitialTeacher);
        assert_eq!(
            state.download(teacher),
            Some(Ok(Bytes::from_static(b"teacher")))
        );
        let request = |step| CheckpointRequest {
            step,
            ..checkpoint_request(1, 3)
        };
        let refused = state.check_checkpoint(0, &request(3)).unwrap_err();
        assert!(
            matches!(refused, StateError::WrongStep { after: 3, .. }),
            "{refused}"
        );
        assert_eq!(state.check_checkpoint(0, &request(4)), Ok(()));
        let at_start = RunState::new(2, 1..3, Some(resumed_at(0)), 0);
        assert!(matches!(
            at_start.download(teacher),
            Some(Err(StateError::NotServed(_)))
        ));
        assert_eq!(at_start.teacher, Some(Bytes::from_static(b"student")));
    }

    /// `--max-restarts`: a lost rank goes to the next worker that registers, on a new ring,
    /// from the survivor's point; a rank lost during a checkpoint, or with no restart left,
    /// says why the run ends.
    #[test]
    fn a_lost_rank_is_taken_by_the_next_registration_unless_a_checkpoint_is_under_way() {
        let planned = || {
            let mut state = RunState::new(2, 0..3, None, 1);
            for rank in 0..2 {
                state.register(&format!("w{rank}:1"), "host").unwrap();
                state.note_pid(rank, 100 + rank as u32);
                state.mark_ready(rank, ready(rank as u32, 20));
            }
            state.plan(&config(2, None)).unwrap().unwrap();
            state
        };
        let mut state = planned();
        assert_eq!(state.rank_of_pid(101), Some(1));
        state.lose(1, "rank 1 lost").unwrap();
        let point = Point {
            epoch: 0,
            step: 3,
            global_step: 3,
        };
        state.survive(0, 0, point);
        assert_eq!(state.reformed_after(0), None, "rank 1 is not back");
        let (rank, _) = state.register("w9:1", "host").unwrap();
        assert_eq!((rank, state.registration(1).unwrap().generation), (1, 1));
        let reformed = state.reformed_after(0).unwrap();
        assert_eq!((reformed.point, reformed.donor), (point, 0));
        assert_eq!(state.peers().unwrap(), ["w0:1", "w9:1"]);
        // The donor alone uploads the generation's state.
        let weights = BlobKey::at(BlobKind::RecoveryWeights, 1, 0);
        assert!(state.admit_upload(1, weights, 1).is_err());
        assert_eq!(state.admit_upload(0, weights, 1), Ok(()));
        let spent = state.lose(0, "rank 0 lost").unwrap_err();
        assert!(spent.contains("--max-restarts 1 used up"), "{spent}");

        let mut checkpointing = planned();
        checkpointing
            .agree_checkpoint(0, 0, fingerprint(1))
            .unwrap();
        let refused = checkpointing.lose(1, "rank 1 lost").unwrap_err();
        assert!(refused.contains("during a checkpoint"), "{refused}");
    }
}
