//! What the coordinator knows about a run, and every rule of how it changes: registration,
//! the agreed epoch length, blobs, the epoch-end agreement, heartbeats and the stop. Plain
//! data with methods, so each rule is tested without a server; [`crate::run::Run`] shares
//! it between the handlers.

use std::collections::HashMap;
use std::time::{Duration, Instant};

use bytes::Bytes;
use model::config::TrainConfig;
use proto::blob::describe;
use proto::{BlobId, BlobKind, Phase, ReadyRequest, StepReport};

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
    #[error("the coordinator does not take uploads of {0} in this run")]
    UploadRefused(String),
    #[error("a fresh run has no initial optimizer state")]
    NoInitialOptimizer,
    #[error("the replicas diverged: their weights differ at the end of epoch {epoch} ({listing})")]
    Diverged { epoch: u32, listing: String },
    #[error("epoch {0} ended without rank 0's checkpoint upload")]
    MissingUpload(u32),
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
    pub weights: Bytes,
    pub optimizer: Bytes,
    pub tally: EpochTally,
    pub num_samples: u64,
}

/// The run's state. Ranks are indices into the registration order.
#[derive(Debug)]
pub struct RunState {
    world: usize,
    workers: Vec<Registration>,
    ready: Vec<Option<ReadyRequest>>,
    steps_per_epoch: Option<u64>,
    num_samples: u64,
    blobs: HashMap<BlobKey, Bytes>,
    /// Per epoch, each rank's weights hash once it has reported it.
    hashes: HashMap<u32, Vec<Option<u64>>>,
    /// The newest epoch whose checkpoint is written.
    checkpointed: Option<u32>,
    tally: EpochTally,
    finished: Vec<bool>,
    stopped: Option<String>,
}

impl RunState {
    /// A run of `world` workers; a resumed one starts holding the checkpoint's weights and
    /// optimizer state.
    pub fn new(world: usize, initial: Option<(Bytes, Bytes)>) -> Self {
        let mut blobs = HashMap::new();
        if let Some((weights, optimizer)) = initial {
            blobs.insert(BlobKey::new(BlobKind::InitialWeights, 0), weights);
            blobs.insert(BlobKey::new(BlobKind::InitialOptimizer, 0), optimizer);
        }
        RunState {
            world,
            workers: Vec::new(),
            ready: vec![None; world],
            steps_per_epoch: None,
            num_samples: 0,
            blobs,
            hashes: HashMap::new(),
            checkpointed: None,
            tally: EpochTally::default(),
            finished: vec![false; world],
            stopped: None,
        }
    }

    /// Gives the next rank to a worker.
    pub fn register(&mut self, peer_address: &str, hostname: &str) -> Result<usize, StateError> {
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
        Ok(self.workers.len() - 1)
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

    /// The rank a request speaks for, if it is registered.
    pub fn rank(&self, rank: u32) -> Result<usize, StateError> {
        let index = rank as usize;
        if index < self.workers.len() {
            Ok(index)
        } else {
            Err(StateError::UnknownRank(rank))
        }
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
            Ok(steps as u64)
        });
        Some(result)
    }

    pub fn steps_per_epoch(&self) -> Option<u64> {
        self.steps_per_epoch
    }

    pub fn put_blob(&mut self, key: BlobKey, data: Bytes) {
        self.blobs.insert(key, data);
    }

    pub fn blob(&self, key: BlobKey) -> Option<Bytes> {
        self.blobs.get(&key).cloned()
    }

    pub fn tally(&mut self, report: &StepReport) {
        self.tally.add(report);
    }

    /// Records the validation figures of the epoch under way, as a rank reported them.
    pub fn validated(&mut self, figures: &HashMap<String, f64>) {
        self.tally.set_validation(figures);
    }

    /// Records `rank`'s weights hash at the end of `epoch`. When it is the last to arrive,
    /// the hashes must agree and rank 0's upload be there; the epoch's tally is then handed
    /// over for the checkpoint (`Ok(None)` while ranks are missing).
    pub fn end_epoch(
        &mut self,
        rank: usize,
        epoch: u32,
        weights_hash: u64,
    ) -> Result<Option<AgreedEpoch>, StateError> {
        let world = self.world;
        let hashes = self
            .hashes
            .entry(epoch)
            .or_insert_with(|| vec![None; world]);
        hashes[rank] = Some(weights_hash);
        let Some(hashes) = hashes.iter().copied().collect::<Option<Vec<u64>>>() else {
            return Ok(None);
        };
        if hashes.iter().any(|h| *h != hashes[0]) {
            let listing: Vec<String> = hashes
                .iter()
                .enumerate()
                .map(|(r, h)| format!("rank {r}: {h:016x}"))
                .collect();
            return Err(StateError::Diverged {
                epoch: epoch + 1,
                listing: listing.join(", "),
            });
        }
        let weights = self.blob(BlobKey::new(BlobKind::EpochWeights, epoch));
        let optimizer = self.blob(BlobKey::new(BlobKind::EpochOptimizer, epoch));
        let (Some(weights), Some(optimizer)) = (weights, optimizer) else {
            return Err(StateError::MissingUpload(epoch + 1));
        };
        Ok(Some(AgreedEpoch {
            weights_hash: hashes[0],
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

/// What an upload of `key` may be in a run that starts fresh or resumes, of `epochs` epochs.
pub fn check_upload(key: BlobKey, resume: bool, epochs: usize) -> Result<(), StateError> {
    let accepted = match key.kind {
        BlobKind::InitialWeights => !resume,
        BlobKind::EpochWeights | BlobKind::EpochOptimizer => (key.epoch as usize) < epochs,
        BlobKind::InitialOptimizer | BlobKind::Unspecified => false,
    };
    if accepted {
        Ok(())
    } else {
        let id = BlobId {
            kind: key.kind as i32,
            epoch: key.epoch,
        };
        Err(StateError::UploadRefused(describe(&id)))
    }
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

    /// Two workers registered and ready with `samples` each.
    fn two_ready(samples: [u64; 2]) -> RunState {
        let mut state = RunState::new(2, None);
        for (rank, n) in samples.into_iter().enumerate() {
            assert_eq!(state.register(&format!("w{rank}:1"), "host"), Ok(rank));
            state.mark_ready(rank, ready(rank as u32, n));
        }
        state
    }

    #[test]
    fn ranks_follow_registration_and_the_run_fills_up() {
        let mut state = RunState::new(2, None);
        assert_eq!(state.register("a:1", "ha"), Ok(0));
        assert_eq!(state.peers(), None);
        assert_eq!(state.register("b:1", "hb"), Ok(1));
        assert_eq!(state.register("c:1", "hc"), Err(StateError::Full(2)));
        assert_eq!(state.peers().unwrap(), ["a:1", "b:1"]);
        assert_eq!(state.rank(1), Ok(1));
        assert_eq!(state.rank(2), Err(StateError::UnknownRank(2)));
    }

    #[test]
    fn the_plan_waits_for_every_worker_then_splits_the_samples() {
        let mut state = RunState::new(2, None);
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

    #[test]
    fn an_epoch_ends_when_every_hash_agrees_and_the_upload_is_there() {
        let mut state = two_ready([20, 20]);
        state.put_blob(
            BlobKey::new(BlobKind::EpochWeights, 0),
            Bytes::from_static(b"w"),
        );
        state.put_blob(
            BlobKey::new(BlobKind::EpochOptimizer, 0),
            Bytes::from_static(b"o"),
        );
        state.tally(&StepReport::default());
        assert!(state.end_epoch(1, 0, 7).unwrap().is_none());
        let agreed = state.end_epoch(0, 0, 7).unwrap().unwrap();
        assert_eq!((agreed.weights_hash, &agreed.weights[..]), (7, &b"w"[..]));
        assert_eq!(agreed.tally.summary()["images"], 0);
        assert!(!state.is_checkpointed(0));
        state.checkpoint_written(0);
        assert!(state.is_checkpointed(0));
        // The teacher of the next epoch stays; the optimizer state goes.
        assert!(
            state
                .blob(BlobKey::new(BlobKind::EpochWeights, 0))
                .is_some()
        );
        assert!(
            state
                .blob(BlobKey::new(BlobKind::EpochOptimizer, 0))
                .is_none()
        );
    }

    #[test]
    fn diverged_replicas_and_a_missing_upload_end_the_epoch_in_error() {
        let mut state = two_ready([20, 20]);
        state.end_epoch(0, 0, 1).unwrap();
        let err = state.end_epoch(1, 0, 2).unwrap_err();
        assert_eq!(
            err.to_string(),
            "the replicas diverged: their weights differ at the end of epoch 1 \
             (rank 0: 0000000000000001, rank 1: 0000000000000002)"
        );
        state.end_epoch(0, 1, 5).unwrap();
        assert_eq!(
            state.end_epoch(1, 1, 5).unwrap_err(),
            StateError::MissingUpload(2)
        );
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
        let mut state = RunState::new(2, None);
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
    fn uploads_are_taken_only_where_the_run_expects_them() {
        let initial = BlobKey::new(BlobKind::InitialWeights, 0);
        assert_eq!(check_upload(initial, false, 3), Ok(()));
        assert!(check_upload(initial, true, 3).is_err());
        assert_eq!(
            check_upload(BlobKey::new(BlobKind::EpochWeights, 2), false, 3),
            Ok(())
        );
        assert!(check_upload(BlobKey::new(BlobKind::EpochOptimizer, 3), false, 3).is_err());
        assert!(check_upload(BlobKey::new(BlobKind::InitialOptimizer, 0), true, 3).is_err());
        let unspecified = BlobId { kind: 0, epoch: 0 };
        assert_eq!(
            BlobKey::from_wire(&unspecified),
            Err(StateError::NoBlobKind)
        );
    }
}
