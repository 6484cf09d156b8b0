//! What the coordinator knows about the run, shared by the service handlers and the
//! supervisor, and how handlers wait for the others.

use std::collections::{BTreeMap, HashMap};
use std::path::PathBuf;
use std::sync::Mutex;
use std::time::{Duration, Instant};

use bytes::Bytes;
use model::config::TrainConfig;
use proto::{BlobKind, ReadyRequest, StepReport};
use tokio::sync::{mpsc, watch};
use tonic::Status;

use crate::metrics::Event;

/// Where training starts.
#[derive(Clone, Debug)]
pub struct Start {
    /// First epoch to train, 0-based.
    pub epoch: usize,
    /// Optimiser steps before it.
    pub global_step: u64,
    /// A checkpoint provides the initial weights and optimizer state.
    pub resume: bool,
}

pub struct Registration {
    pub peer_address: String,
    pub hostname: String,
    pub last_seen: Instant,
}

/// Sums over an epoch's step reports, for its summary.
#[derive(Default)]
pub struct EpochTally {
    pub reports: u64,
    pub losses: BTreeMap<String, f64>,
    pub images: u64,
    /// Rank 0's step times and their split.
    pub seconds: [f64; 4],
    pub rank0_steps: u64,
}

#[derive(Default)]
pub struct Inner {
    pub workers: Vec<Registration>,
    pub ready: Vec<Option<ReadyRequest>>,
    pub steps_per_epoch: Option<u64>,
    pub num_samples: u64,
    pub blobs: HashMap<(i32, u32), Bytes>,
    pub hashes: HashMap<u32, Vec<Option<u64>>>,
    /// The newest epoch whose checkpoint is written.
    pub checkpointed: Option<u32>,
    pub tally: EpochTally,
    pub finished: Vec<bool>,
    pub abort: Option<String>,
}

pub struct Run {
    pub config: TrainConfig,
    pub config_json: String,
    pub run_id: String,
    pub start: Start,
    pub out: PathBuf,
    pub events: mpsc::UnboundedSender<Event>,
    inner: Mutex<Inner>,
    changed: watch::Sender<u64>,
}

impl Run {
    pub fn new(
        config: TrainConfig,
        start: Start,
        out: PathBuf,
        events: mpsc::UnboundedSender<Event>,
        initial: Option<(Bytes, Bytes)>,
    ) -> Self {
        let config_json = serde_json::to_string(&config).expect("TrainConfig serialises");
        let mut inner = Inner {
            ready: vec![None; config.workers],
            finished: vec![false; config.workers],
            ..Inner::default()
        };
        if let Some((weights, optimizer)) = initial {
            inner
                .blobs
                .insert((BlobKind::InitialWeights as i32, 0), weights);
            inner
                .blobs
                .insert((BlobKind::InitialOptimizer as i32, 0), optimizer);
        }
        let run_id = format!("{:016x}", rand::random::<u64>());
        Run {
            config,
            config_json,
            run_id,
            start,
            out,
            events,
            inner: Mutex::new(inner),
            changed: watch::Sender::new(0),
        }
    }

    pub fn world(&self) -> usize {
        self.config.workers
    }

    /// Changes the state and wakes every waiter.
    pub fn update<R>(&self, change: impl FnOnce(&mut Inner) -> R) -> R {
        let result = change(&mut self.inner.lock().expect("no panics under the lock"));
        self.changed.send_modify(|v| *v += 1);
        result
    }

    /// Reads the state.
    pub fn read<R>(&self, look: impl FnOnce(&Inner) -> R) -> R {
        look(&self.inner.lock().expect("no panics under the lock"))
    }

    /// Waits until `ready` gives an answer; fails at once when the run is aborted.
    pub async fn wait<T>(
        &self,
        mut ready: impl FnMut(&mut Inner) -> Option<Result<T, Status>>,
    ) -> Result<T, Status> {
        let mut changes = self.changed.subscribe();
        loop {
            {
                let mut inner = self.inner.lock().expect("no panics under the lock");
                if let Some(reason) = &inner.abort {
                    return Err(Status::aborted(format!("the run is stopped: {reason}")));
                }
                if let Some(answer) = ready(&mut inner) {
                    return answer;
                }
            }
            changes
                .changed()
                .await
                .map_err(|_| Status::unavailable("the coordinator is shutting down"))?;
        }
    }

    /// Stops the run (the first reason is kept): every waiting call fails with it and every
    /// heartbeat tells its worker to stop.
    pub fn abort(&self, reason: impl Into<String>) {
        let reason = reason.into();
        self.update(|inner| {
            if inner.abort.is_none() {
                tracing::error!("stopping the run: {reason}");
                inner.abort = Some(reason);
            }
        });
    }

    pub fn aborted(&self) -> Option<String> {
        self.read(|inner| inner.abort.clone())
    }

    /// Resolves when every worker has finished (Ok) or the run is aborted (Err).
    pub async fn finished(&self) -> Result<(), String> {
        let world = self.world();
        let done = self
            .wait(|inner| {
                (inner.finished.iter().filter(|f| **f).count() == world).then_some(Ok(()))
            })
            .await;
        done.map_err(|_| {
            self.aborted()
                .unwrap_or_else(|| "shutting down".to_string())
        })
    }

    /// Registered workers silent for longer than `timeout`, as a message.
    pub fn silent_workers(&self, timeout: Duration) -> Option<String> {
        self.read(|inner| {
            let silent: Vec<String> = inner
                .workers
                .iter()
                .enumerate()
                .filter(|(rank, w)| !inner.finished[*rank] && w.last_seen.elapsed() > timeout)
                .map(|(rank, w)| format!("rank {rank} ({} at {})", w.hostname, w.peer_address))
                .collect();
            (!silent.is_empty()).then(|| {
                format!(
                    "no heartbeat for {} s from {}",
                    timeout.as_secs(),
                    silent.join(", ")
                )
            })
        })
    }

    pub fn registered(&self) -> usize {
        self.read(|inner| inner.workers.len())
    }

    /// Adds a step report to the epoch's tally.
    pub fn tally(&self, report: &StepReport) {
        self.update(|inner| {
            let tally = &mut inner.tally;
            tally.reports += 1;
            for (name, value) in &report.losses {
                *tally.losses.entry(name.clone()).or_default() += value;
            }
            tally.images += u64::from(report.images);
            if report.rank == 0 {
                tally.rank0_steps += 1;
                let times = [
                    report.step_seconds,
                    report.data_seconds,
                    report.compute_seconds,
                    report.allreduce_seconds,
                ];
                for (sum, t) in tally.seconds.iter_mut().zip(times) {
                    *sum += t;
                }
            }
        });
    }
}

impl EpochTally {
    /// Mean losses over all reports, throughput and rank 0's time split.
    pub fn summary(&self) -> serde_json::Value {
        let n = self.reports.max(1) as f64;
        let losses: BTreeMap<&String, f64> = self.losses.iter().map(|(k, v)| (k, v / n)).collect();
        let [step, data, compute, allreduce] = self.seconds;
        let steps = self.rank0_steps.max(1) as f64;
        serde_json::json!({
            "losses": losses,
            "images": self.images,
            "images_per_second": if step > 0.0 { self.images as f64 / step } else { 0.0 },
            "mean_step_seconds": step / steps,
            "mean_data_seconds": data / steps,
            "mean_compute_seconds": compute / steps,
            "mean_allreduce_seconds": allreduce / steps,
        })
    }
}
