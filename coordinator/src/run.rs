//! The run as the service handlers and the supervisor share it: its fixed facts, and its
//! [`RunState`] behind a lock with a way to wait for it to change.

use std::num::NonZeroUsize;
use std::path::PathBuf;
use std::sync::Mutex;
use std::time::{Duration, Instant};

use config::TrainConfig;
use tokio::sync::{mpsc, watch};

use crate::mark::Point;
use crate::recorder::Event;
use crate::state::{Initial, RunState, STALL_FACTOR, StateError};

impl Start {
    /// A fresh run's: from the start.
    pub fn fresh() -> Start {
        Start {
            at: Point::ORIGIN,
            resume: false,
        }
    }
}

/// Where training starts.
#[derive(Clone, Debug)]
pub struct Start {
    /// The first epoch to train (0-based), its steps done before (a resume from a checkpoint
    /// inside it) and the run's optimiser steps before this start.
    pub at: Point,
    /// A checkpoint provides the initial weights and optimizer state.
    pub resume: bool,
}

pub struct Run {
    pub config: TrainConfig,
    /// The configuration as every worker receives it.
    pub config_json: String,
    /// Names this run in the ring's handshake, so that workers of two runs never pair.
    pub run_id: String,
    pub start: Start,
    pub out: PathBuf,
    /// `--keep-last`: how many checkpoints to keep after each write (all when `None`).
    pub keep_last: Option<NonZeroUsize>,
    pub events: mpsc::UnboundedSender<Event>,
    state: Mutex<RunState>,
    changed: watch::Sender<u64>,
}

impl Run {
    /// `initial` holds a checkpoint's blobs when resuming.
    pub fn new(
        config: TrainConfig,
        start: Start,
        out: PathBuf,
        events: mpsc::UnboundedSender<Event>,
        initial: Option<Initial>,
    ) -> Self {
        let config_json = serde_json::to_string(&config).expect("TrainConfig serialises");
        let epochs = start.at.epoch as u32..config.epochs as u32;
        let state = RunState::new(config.workers, epochs, initial, config.max_restarts);
        Run {
            config,
            config_json,
            run_id: format!("{:016x}", rand::random::<u64>()),
            start,
            out,
            keep_last: None,
            events,
            state: Mutex::new(state),
            changed: watch::Sender::new(0),
        }
    }

    pub fn world(&self) -> usize {
        self.config.workers
    }

    /// Changes the state and wakes every waiter.
    pub fn update<R>(&self, change: impl FnOnce(&mut RunState) -> R) -> R {
        let result = change(&mut self.lock());
        self.changed.send_modify(|v| *v += 1);
        result
    }

    /// Reads the state.
    pub fn read<R>(&self, look: impl FnOnce(&RunState) -> R) -> R {
        look(&self.lock())
    }

    /// Waits until `ready` gives an answer; fails at once when the run is stopped.
    pub async fn wait<T>(
        &self,
        mut ready: impl FnMut(&mut RunState) -> Option<Result<T, StateError>>,
    ) -> Result<T, StateError> {
        let mut changes = self.changed.subscribe();
        loop {
            {
                let mut state = self.lock();
                if let Some(reason) = state.stopped() {
                    return Err(StateError::Stopped(reason.to_string()));
                }
                if let Some(answer) = ready(&mut state) {
                    return answer;
                }
            }
            // The sender lives in `self`: it cannot close while we borrow it.
            let _ = changes.changed().await;
        }
    }

    /// Stops the run (the first reason is kept): every waiting call fails with it and every
    /// heartbeat tells its worker to stop.
    pub fn stop(&self, reason: impl Into<String>) {
        let reason = reason.into();
        self.update(|state| {
            if state.stop(reason.clone()) {
                tracing::error!("stopping the run: {reason}");
            }
        });
    }

    /// Resolves when every worker has finished (Ok) or the run is stopped (Err, the reason).
    pub async fn finished(&self) -> Result<(), String> {
        let done = self
            .wait(|state| state.all_finished().then_some(Ok(())))
            .await;
        done.map_err(|e| match e {
            StateError::Stopped(reason) => reason,
            other => other.to_string(),
        })
    }

    /// The newest checkpoint a stopped run can go on from: this start's last one written,
    /// else the one it resumed.
    pub fn last_checkpoint(&self) -> Option<PathBuf> {
        let written = self.read(RunState::checkpointed);
        let resumed = self.start.resume.then(|| self.start.at.mark());
        written
            .or(resumed)
            .map(|mark| crate::checkpoint::dir_of(&self.out, mark))
    }

    pub fn registered(&self) -> usize {
        self.read(RunState::registered)
    }

    /// The id of the ring of `generation` in the ring's handshake: the run's, then one for
    /// each re-formed ring, so that a stream of an older ring is refused.
    pub fn ring_id(&self, generation: u32) -> String {
        match generation {
            0 => self.run_id.clone(),
            g => format!("{}.{g}", self.run_id),
        }
    }

    /// With `--max-restarts`: the workers silent for longer than `timeout` are lost, for
    /// workers that register in their place (the run stops when none may). Returns their
    /// process ids.
    pub fn lose_silent(&self, timeout: Duration) -> Vec<u32> {
        if self.config.max_restarts == 0 {
            return Vec::new();
        }
        let now = Instant::now();
        let lost = self.update(|state| {
            let silent = state.silent_ranks(timeout, now);
            for (rank, _) in &silent {
                let why = format!("rank {rank} lost: no heartbeat for {} s", timeout.as_secs());
                state.lose(*rank, &why)?;
            }
            Ok::<_, String>(silent)
        });
        match lost {
            Ok(silent) => {
                for (rank, _) in &silent {
                    tracing::warn!(
                        "rank {rank} is silent: waiting for a worker to register in its place \
                         (--max-restarts; `worker --coordinator URL` starts one)"
                    );
                }
                silent.into_iter().map(|(_, pid)| pid).collect()
            }
            Err(reason) => {
                self.stop(reason);
                Vec::new()
            }
        }
    }

    /// The local worker process `pid` failed (`why`): whether a worker started in its place
    /// takes its rank; the run is stopped when not.
    pub fn lose_process(&self, pid: u32, why: &str) -> bool {
        let lost = self.update(|state| match state.rank_of_pid(pid) {
            Some(rank) => state.lose(rank, &format!("rank {rank} lost: {why}")),
            None => Err(why.to_string()),
        });
        match lost {
            Ok(()) => {
                tracing::warn!("{why}: starting a worker in its place (--max-restarts)");
                true
            }
            Err(reason) => {
                self.stop(reason);
                false
            }
        }
    }

    /// Workers lost to the run, as a message: silent for longer than `timeout`
    /// (`--heartbeat-timeout`), or training without moving for [`STALL_FACTOR`] times it.
    pub fn silent_workers(&self, timeout: Duration) -> Option<String> {
        let now = Instant::now();
        self.read(|state| {
            let lost: Vec<String> = [
                state.silent_workers(timeout, now),
                state.stalled_workers(timeout * STALL_FACTOR, now),
            ]
            .into_iter()
            .flatten()
            .collect();
            (!lost.is_empty()).then(|| lost.join("; "))
        })
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, RunState> {
        self.state.lock().expect("no panics under the lock")
    }
}

#[cfg(test)]
mod tests {
    use std::sync::Arc;

    use bytes::Bytes;

    use super::*;
    use crate::mark::Mark;

    fn run(workers: usize) -> Arc<Run> {
        let mut config = TrainConfig::baseline("d".into(), "s".into());
        config.workers = workers;
        let (events, _) = mpsc::unbounded_channel();
        Arc::new(Run::new(config, Start::fresh(), "out".into(), events, None))
    }

    #[tokio::test]
    async fn a_waiter_wakes_when_the_state_it_waits_for_arrives() {
        let run = run(2);
        let waiter = tokio::spawn({
            let run = Arc::clone(&run);
            async move { run.wait(|state| state.peers().map(Ok)).await }
        });
        run.update(|state| state.register("a:1", "h").unwrap());
        tokio::task::yield_now().await;
        assert!(!waiter.is_finished());
        run.update(|state| state.register("b:1", "h").unwrap());
        assert_eq!(waiter.await.unwrap().unwrap(), ["a:1", "b:1"]);
    }

    #[tokio::test]
    async fn a_stop_fails_every_waiter_with_the_first_reason() {
        let run = run(1);
        let finished = tokio::spawn({
            let run = Arc::clone(&run);
            async move { run.finished().await }
        });
        run.stop("rank 0 failed");
        run.stop("later");
        assert_eq!(finished.await.unwrap(), Err("rank 0 failed".to_string()));
        let late = run.wait(|_| Some(Ok(()))).await;
        assert_eq!(late, Err(StateError::Stopped("rank 0 failed".into())));
    }

    #[test]
    fn the_last_checkpoint_is_this_starts_newest_else_the_one_resumed() {
        let fresh = run(2);
        assert_eq!(fresh.last_checkpoint(), None);
        fresh.update(|state| state.checkpoint_written(&agreed(Mark::epoch_start(2))));
        let second = PathBuf::from("out/checkpoints/epoch-0002");
        assert_eq!(fresh.last_checkpoint(), Some(second));
        let inside = Mark { epoch: 2, step: 7 };
        fresh.update(|state| state.checkpoint_written(&agreed(inside)));
        let third = PathBuf::from("out/checkpoints/epoch-0003-step-000007");
        assert_eq!(fresh.last_checkpoint(), Some(third));
        let mut config = TrainConfig::baseline("d".into(), "s".into());
        config.epochs = 5;
        let start = Start {
            at: Point {
                epoch: 3,
                step: 0,
                global_step: 12,
            },
            resume: true,
        };
        let (events, _) = mpsc::unbounded_channel();
        let initial = Some(Initial {
            weights: Bytes::new(),
            optimizer: Bytes::new(),
            teacher: None,
            step: 0,
        });
        let resumed = Run::new(config, start, "out".into(), events, initial);
        let third = PathBuf::from("out/checkpoints/epoch-0003");
        assert_eq!(resumed.last_checkpoint(), Some(third));
    }

    /// An agreement on the checkpoint at `mark`, as far as writing it goes.
    fn agreed(mark: Mark) -> crate::state::Agreed {
        crate::state::Agreed {
            mark,
            epoch: mark.epoch as u32,
            step: mark.step,
            weights_hash: 0,
            weights_sha256: String::new(),
            weights: Bytes::new(),
            optimizer: Bytes::new(),
            teacher: None,
            summary: records::EpochSummary::default(),
            pictures: Vec::new(),
            num_samples: 0,
        }
    }

    #[tokio::test]
    async fn the_run_finishes_when_every_worker_has() {
        let run = run(2);
        for rank in 0..2 {
            run.update(|state| {
                state.register("a:1", "h").unwrap();
                state.finish(rank);
            });
        }
        assert_eq!(run.finished().await, Ok(()));
    }
}
