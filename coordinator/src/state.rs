//! What the coordinator knows about a run, and every rule of how it changes: registration
//! and credentials, the agreed epoch length, who uploads which blob and how large it may be,
//! the epoch-end agreement, heartbeats and the stop. Plain data with methods, so each rule is
//! tested without a server; [`crate::run::Run`] shares it between the handlers.

use std::collections::HashMap;
use std::ops::Range;
use std::time::{Duration, Instant};

use bytes::Bytes;
use model::config::TrainConfig;
use proto::blob::describe;
use proto::credential::Credential;
use proto::{BlobId, BlobKind, EpochEndRequest, Phase, ReadyRequest, StepReport};
use tonic::metadata::MetadataMap;

use crate::credentials::Credentials;
use crate::tally::EpochTally;

/// A training worker whose position has not moved for this many times `--heartbeat-timeout`
/// (20 min at its default of 60 s) is stalled and the run stops. Generous on purpose: a
/// GPU's first step compiles and tunes kernels for minutes (over 200 s measured on an H100,
/// with no end seen), and a peer stalled inside the ring is named sooner by the workers'
/// own `--ring-timeout` (900 s by default). What this catches is what no deadline can: a
/// trainer stuck in its computation while its heartbeat, a task of its own, goes on.
pub const STALL_FACTOR: u32 = 20;

/// Names a blob the coordinator holds: its kind and epoch.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct BlobKey {
    pub kind: BlobKind,
    pub epoch: u32,
}

impl BlobKey {
    pub fn new(kind: BlobKind, epoch: u32) -> Self {
        BlobKey { kind, epoch }
    }

    /// The key of a blob named on the wire; an unknown or missing kind is an error.
    pub fn from_wire(id: &BlobId) -> Result<Self, StateError> {
        match BlobKind::try_from(id.kind) {
            Ok(BlobKind::Unspecified) | Err(_) => Err(StateError::NoBlobKind),
            Ok(kind) => Ok(BlobKey::new(kind, id.epoch)),
        }
    }

    /// `kind (epoch N)`, for messages.
    fn describe(self) -> String {
        describe(&BlobId {
            kind: self.kind as i32,
            epoch: self.epoch,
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
            BlobKind::InitialWeights | BlobKind::EpochWeights => {
                self.parameters.saturating_add(self.statistics)
            }
            BlobKind::InitialOptimizer | BlobKind::EpochOptimizer => {
                self.parameters.saturating_mul(2)
            }
            BlobKind::Unspecified => 0,
        };
        values.saturating_mul(4).saturating_add(BLOB_SLACK_BYTES)
    }
}

/// What a replica says its weights are at an epoch's end: their `weights_hash`, and the
/// SHA-256 of the bytes rank 0 uploads of them (64 lowercase hex digits).
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Fingerprint {
    pub hash: u64,
    pub sha256: String,
}

impl Fingerprint {
    fn describe(&self) -> String {
        let short = self.sha256.get(..16).unwrap_or(&self.sha256);
        format!("{:016x} sha256 {short}..", self.hash)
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
    #[error("the replicas diverged: their weights differ at the end of epoch {epoch} ({listing})")]
    Diverged { epoch: u32, listing: String },
    #[error("epoch {0} ended without rank 0's checkpoint upload")]
    MissingUpload(u32),
}

fn for_rank(rank: &Option<u32>) -> String {
    rank.map_or("this call".to_string(), |r| format!("rank {r}"))
}

/// Where a worker said it was in a heartbeat.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Progress {
    pub phase: Phase,
    /// 0-based, as on the wire.
    pub epoch: u32,
    pub step: u64,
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
}

impl Registration {
    fn describe(&self, rank: usize) -> String {
        format!("rank {rank} ({} at {})", self.hostname, self.peer_address)
    }
}

/// An epoch every replica ended with the same weights: what its checkpoint needs.
#[derive(Debug)]
pub struct AgreedEpoch {
    pub weights_hash: u64,
    /// What `weights` must hash to: the bytes every replica says it holds.
    pub weights_sha256: String,
    pub weights: Bytes,
    pub optimizer: Bytes,
    pub tally: EpochTally,
    pub num_samples: u64,
}

/// The run's state. Ranks are indices into the registration order.
#[derive(Debug)]
pub struct RunState {
    world: usize,
    /// The epochs this start of the run trains, 0-based.
    epochs: Range<u32>,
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
    /// Each rank's fingerprint at the end of the epoch in progress, once it has reported it.
    fingerprints: Vec<Option<Fingerprint>>,
    /// The newest epoch whose replicas agreed, and the newest whose checkpoint is written.
    agreed: Option<u32>,
    checkpointed: Option<u32>,
    tally: EpochTally,
    finished: Vec<bool>,
    stopped: Option<String>,
}

impl RunState {
    /// A run of `world` workers training `epochs`; a resumed one starts holding the
    /// checkpoint's weights and optimizer state.
    pub fn new(world: usize, epochs: Range<u32>, initial: Option<(Bytes, Bytes)>) -> Self {
        let resume = initial.is_some();
        let mut blobs = HashMap::new();
        if let Some((weights, optimizer)) = initial {
            blobs.insert(BlobKey::new(BlobKind::InitialWeights, 0), weights);
            blobs.insert(BlobKey::new(BlobKind::InitialOptimizer, 0), optimizer);
        }
        RunState {
            world,
            epochs,
            resume,
            workers: Vec::new(),
            credentials: Credentials::default(),
            ready: vec![None; world],
            steps_per_epoch: None,
            num_samples: 0,
            model_size: None,
            blobs,
            fingerprints: vec![None; world],
            agreed: None,
            checkpointed: None,
            tally: EpochTally::default(),
            finished: vec![false; world],
            stopped: None,
        }
    }

    /// Gives the next rank to a worker, and the credential its later calls carry.
    pub fn register(
        &mut self,
        peer_address: &str,
        hostname: &str,
    ) -> Result<(usize, Credential), StateError> {
        if self.workers.len() == self.world {
            return Err(StateError::Full(self.world));
        }
        let now = Instant::now();
        self.workers.push(Registration {
            peer_address: peer_address.to_string(),
            hostname: hostname.to_string(),
            last_seen: now,
            progress: None,
            moved: now,
        });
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
        if rank != 0 {
            return Err(StateError::NotUploader { rank, blob });
        }
        let refused = |why: String| StateError::UploadRefused {
            blob: key.describe(),
            why,
        };
        let Some(size) = self.model_size else {
            return Err(refused("not before every worker is ready".into()));
        };
        let in_progress = self.epoch_in_progress();
        let of_the_epoch = key.epoch == in_progress && self.epochs.contains(&key.epoch);
        match key.kind {
            BlobKind::InitialWeights | BlobKind::InitialOptimizer if self.resume => {
                return Err(refused("a resumed run starts from its checkpoint".into()));
            }
            BlobKind::InitialOptimizer => {
                return Err(refused("a fresh run starts without one".into()));
            }
            BlobKind::InitialWeights if key.epoch == 0 => {}
            BlobKind::EpochWeights | BlobKind::EpochOptimizer if of_the_epoch => {}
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
    /// initial optimizer state of a resumed run, and an epoch's weights (the next epoch's
    /// teacher) once its checkpoint is written, so never bytes the replicas did not agree on.
    pub fn download(&self, key: BlobKey) -> Option<Result<Bytes, StateError>> {
        let served = match key.kind {
            BlobKind::InitialWeights => key.epoch == 0,
            BlobKind::InitialOptimizer => self.resume && key.epoch == 0,
            BlobKind::EpochWeights => self.epochs.contains(&key.epoch),
            BlobKind::EpochOptimizer | BlobKind::Unspecified => false,
        };
        if !served {
            return Some(Err(StateError::NotServed(key.describe())));
        }
        if key.kind == BlobKind::EpochWeights && !self.is_checkpointed(key.epoch) {
            return None;
        }
        match self.blobs.get(&key) {
            Some(data) => Some(Ok(data.clone())),
            // Once a checkpoint is written only its weights stay: the rest never comes back.
            None if self.checkpointed.is_some() => Some(Err(StateError::NotServed(key.describe()))),
            None => None,
        }
    }

    /// The epoch whose end the replicas are to agree on next, 0-based.
    fn epoch_in_progress(&self) -> u32 {
        self.agreed.map_or(self.epochs.start, |epoch| epoch + 1)
    }

    pub fn tally(&mut self, report: &StepReport) {
        self.tally.add(report);
    }

    /// Records the validation figures and pictures of the epoch under way, as rank 0
    /// reported them.
    pub fn validated(&mut self, figures: &HashMap<String, f64>, pictures: Vec<proto::Picture>) {
        self.tally.set_validation(figures, pictures);
    }

    /// Refuses an epoch end that is not of the epoch in progress, or whose digest is not one.
    pub fn check_epoch_end(
        &self,
        rank: usize,
        request: &EpochEndRequest,
    ) -> Result<(), StateError> {
        let expected = self.epoch_in_progress();
        if request.epoch != expected {
            return Err(StateError::WrongEpoch {
                rank,
                epoch: u64::from(request.epoch) + 1,
                expected: u64::from(expected) + 1,
            });
        }
        let digest = &request.weights_sha256;
        let hex = |b: u8| b.is_ascii_digit() || (b'a'..=b'f').contains(&b);
        if digest.len() != 64 || !digest.bytes().all(hex) {
            return Err(StateError::MalformedDigest(rank));
        }
        Ok(())
    }

    /// Records `rank`'s fingerprint at the end of `epoch` (the one in progress, as
    /// [`check_epoch_end`](Self::check_epoch_end) checked). When it is the last to arrive, the
    /// fingerprints must agree and rank 0's uploads be there; the epoch's tally is then
    /// handed over for the checkpoint (`Ok(None)` while ranks are missing).
    pub fn end_epoch(
        &mut self,
        rank: usize,
        epoch: u32,
        fingerprint: Fingerprint,
    ) -> Result<Option<AgreedEpoch>, StateError> {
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
        self.agreed = Some(epoch);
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
        let weights = self.blobs.get(&BlobKey::new(BlobKind::EpochWeights, epoch));
        let optimizer = self
            .blobs
            .get(&BlobKey::new(BlobKind::EpochOptimizer, epoch));
        let (Some(weights), Some(optimizer)) = (weights.cloned(), optimizer.cloned()) else {
            return Err(StateError::MissingUpload(epoch + 1));
        };
        let Fingerprint { hash, sha256 } = all.into_iter().next().expect("a world of ranks");
        Ok(Some(AgreedEpoch {
            weights_hash: hash,
            weights_sha256: sha256,
            weights,
            optimizer,
            tally: std::mem::take(&mut self.tally),
            num_samples: self.num_samples,
        }))
    }

    /// The checkpoint of `epoch` is on disk: its waiters may go on, and only its weights
    /// (the next epoch's teacher) stay in memory.
    pub fn checkpoint_written(&mut self, epoch: u32) {
        self.checkpointed = Some(epoch);
        self.blobs
            .retain(|key, _| *key == BlobKey::new(BlobKind::EpochWeights, epoch));
    }

    /// The newest epoch whose checkpoint this start of the run wrote.
    pub fn checkpointed(&self) -> Option<u32> {
        self.checkpointed
    }

    pub fn is_checkpointed(&self, epoch: u32) -> bool {
        self.checkpointed >= Some(epoch)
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
            .filter(|(rank, w)| !self.finished[*rank] && lost(w))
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
        RunState::new(2, 0..3, None)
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

    /// Two workers that agreed on an epoch of 20 samples each in batches of 2.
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

    fn fingerprint(hash: u64) -> Fingerprint {
        Fingerprint {
            hash,
            sha256: format!("{hash:064x}"),
        }
    }

    fn epoch_end(epoch: u32, hash: u64) -> EpochEndRequest {
        EpochEndRequest {
            rank: 0,
            epoch,
            weights_hash: hash,
            weights_sha256: fingerprint(hash).sha256,
            ..Default::default()
        }
    }

    /// Rank 0's uploads at the end of `epoch`.
    fn upload_epoch(state: &mut RunState, epoch: u32) {
        let weights = BlobKey::new(BlobKind::EpochWeights, epoch);
        state
            .put_blob(0, weights, Bytes::from_static(b"w"))
            .unwrap();
        let optimizer = BlobKey::new(BlobKind::EpochOptimizer, epoch);
        state
            .put_blob(0, optimizer, Bytes::from_static(b"o"))
            .unwrap();
    }

    #[test]
    fn an_epoch_ends_when_every_fingerprint_agrees_and_the_upload_is_there() {
        let mut state = two_planned();
        upload_epoch(&mut state, 0);
        state.tally(&StepReport::default());
        assert!(state.end_epoch(1, 0, fingerprint(7)).unwrap().is_none());
        let agreed = state.end_epoch(0, 0, fingerprint(7)).unwrap().unwrap();
        assert_eq!((agreed.weights_hash, &agreed.weights[..]), (7, &b"w"[..]));
        assert_eq!(agreed.weights_sha256, fingerprint(7).sha256);
        assert_eq!(agreed.tally.summary()["images"], 0);
        // The agreed epoch is over: its end is not taken twice; the next one's is.
        let again = state.check_epoch_end(1, &epoch_end(0, 7));
        assert!(matches!(
            again,
            Err(StateError::WrongEpoch {
                epoch: 1,
                expected: 2,
                ..
            })
        ));
        assert_eq!(state.check_epoch_end(1, &epoch_end(1, 7)), Ok(()));
        // Its weights are served once the checkpoint is written, never before.
        let teacher = BlobKey::new(BlobKind::EpochWeights, 0);
        assert!(state.download(teacher).is_none());
        state.checkpoint_written(0);
        assert!(state.is_checkpointed(0));
        // The teacher of the next epoch stays; the optimizer state goes.
        assert_eq!(state.download(teacher), Some(Ok(Bytes::from_static(b"w"))));
        let optimizer = BlobKey::new(BlobKind::EpochOptimizer, 0);
        assert!(!state.blobs.contains_key(&optimizer));
    }

    #[test]
    fn diverged_replicas_and_a_missing_upload_end_the_epoch_in_error() {
        let mut state = two_planned();
        state.end_epoch(0, 0, fingerprint(1)).unwrap();
        let err = state.end_epoch(1, 0, fingerprint(2)).unwrap_err();
        assert_eq!(
            err.to_string(),
            "the replicas diverged: their weights differ at the end of epoch 1 \
             (rank 0: 0000000000000001 sha256 0000000000000000.., \
             rank 1: 0000000000000002 sha256 0000000000000000..)"
        );
        state.end_epoch(0, 1, fingerprint(5)).unwrap();
        assert_eq!(
            state.end_epoch(1, 1, fingerprint(5)).unwrap_err(),
            StateError::MissingUpload(2)
        );
    }

    #[test]
    fn an_epoch_end_names_the_epoch_in_progress_and_a_digest() {
        let state = two_planned();
        assert_eq!(state.check_epoch_end(1, &epoch_end(0, 3)), Ok(()));
        assert_eq!(
            state.check_epoch_end(1, &epoch_end(u32::MAX, 3)),
            Err(StateError::WrongEpoch {
                rank: 1,
                epoch: 1 << 32,
                expected: 1
            })
        );
        for digest in ["", "ABCD", &"0".repeat(63), &"g".repeat(64)] {
            let request = EpochEndRequest {
                weights_sha256: digest.to_string(),
                ..epoch_end(0, 3)
            };
            assert_eq!(
                state.check_epoch_end(1, &request),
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
        for phase in [Phase::EpochEnd, Phase::Starting] {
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
        let initial = BlobKey::new(BlobKind::InitialWeights, 0);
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
            size.max_blob_bytes(BlobKind::EpochWeights),
            56 + BLOB_SLACK_BYTES
        );
        assert_eq!(
            size.max_blob_bytes(BlobKind::EpochOptimizer),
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
        let epoch = |kind, epoch| BlobKey::new(kind, epoch);
        assert_eq!(
            state.admit_upload(0, epoch(BlobKind::EpochWeights, 0), 1),
            Ok(())
        );
        for refused in [
            epoch(BlobKind::EpochWeights, 1),
            epoch(BlobKind::EpochOptimizer, u32::MAX),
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
            state.end_epoch(0, last, fingerprint(1)).unwrap();
            state.end_epoch(1, last, fingerprint(1)).unwrap().unwrap();
        }
        let err = state.admit_upload(0, epoch(BlobKind::EpochWeights, 3), 1);
        assert!(
            matches!(err, Err(StateError::UploadRefused { .. })),
            "{err:?}"
        );
        let resumed = RunState::new(2, 1..3, Some((Bytes::new(), Bytes::new())));
        assert!(matches!(
            resumed.admit_upload(0, initial, 1),
            Err(StateError::UploadRefused { .. })
        ));
        let unspecified = BlobId { kind: 0, epoch: 0 };
        assert_eq!(
            BlobKey::from_wire(&unspecified),
            Err(StateError::NoBlobKind)
        );
    }

    #[test]
    fn only_blobs_that_exist_or_will_are_waited_for() {
        let mut state = two_planned();
        let key = |kind, epoch| BlobKey::new(kind, epoch);
        let initial = key(BlobKind::InitialWeights, 0);
        assert_eq!(state.download(initial), None);
        state
            .put_blob(0, initial, Bytes::from_static(b"i"))
            .unwrap();
        assert_eq!(state.download(initial), Some(Ok(Bytes::from_static(b"i"))));
        for never in [
            key(BlobKind::InitialOptimizer, 0),
            key(BlobKind::EpochOptimizer, 0),
            key(BlobKind::EpochWeights, 3),
            key(BlobKind::InitialWeights, 1),
        ] {
            assert!(matches!(
                state.download(never),
                Some(Err(StateError::NotServed(_)))
            ));
        }
        // What a written checkpoint let go of is not waited for.
        upload_epoch(&mut state, 0);
        state.end_epoch(0, 0, fingerprint(1)).unwrap();
        state.end_epoch(1, 0, fingerprint(1)).unwrap().unwrap();
        state.checkpoint_written(0);
        assert!(matches!(
            state.download(initial),
            Some(Err(StateError::NotServed(_)))
        ));
    }
}
