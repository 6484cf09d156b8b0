//! The heartbeat: tells the coordinator where this worker is every few seconds, and turns its
//! "stop" (or its silence) into an [`Abort`] that interrupts whatever the trainer waits on.

use std::future::Future;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use anyhow::{Result, anyhow};
use proto::{HeartbeatRequest, Phase};
use tokio::sync::watch;

use crate::session::Session;

const INTERVAL: Duration = Duration::from_secs(2);
/// The coordinator counts as lost after this long without an answer.
const PATIENCE: Duration = Duration::from_secs(60);

/// Where training stands, for the heartbeat.
#[derive(Clone, Copy)]
pub struct Position {
    pub phase: Phase,
    pub epoch: u32,
    pub step: u64,
}

/// Tells the trainer that the run stopped, and why.
#[derive(Clone)]
pub struct Abort {
    reason: watch::Receiver<Option<String>>,
}

impl Abort {
    /// An abort and the sender that fires it with a reason.
    fn channel() -> (watch::Sender<Option<String>>, Abort) {
        let (stop, reason) = watch::channel(None);
        (stop, Abort { reason })
    }

    /// Fails when the run was stopped.
    pub fn check(&self) -> Result<()> {
        match &*self.reason.borrow() {
            Some(reason) => Err(anyhow!("the run was stopped: {reason}")),
            None => Ok(()),
        }
    }

    /// Runs `work` unless the run is stopped first.
    pub async fn guard<T>(&self, work: impl Future<Output = Result<T>>) -> Result<T> {
        let mut reason = self.reason.clone();
        tokio::select! {
            result = work => result,
            _ = reason.wait_for(Option::is_some) => Err(self.check().unwrap_err()),
        }
    }
}

/// Starts the heartbeat task of `rank`.
pub fn start(mut session: Session, rank: u32, position: Arc<Mutex<Position>>) -> Abort {
    let (stop, abort) = Abort::channel();
    tokio::spawn(async move {
        let mut last_answer = Instant::now();
        let mut tick = tokio::time::interval(INTERVAL);
        loop {
            tick.tick().await;
            let now = *position.lock().expect("no panics under the lock");
            let request = HeartbeatRequest {
                rank,
                phase: now.phase as i32,
                epoch: now.epoch,
                step: now.step,
            };
            match session.heartbeat(request).await {
                Ok(reply) if reply.stop => {
                    let _ = stop.send(Some(reply.reason));
                    return;
                }
                Ok(_) => last_answer = Instant::now(),
                Err(e) if last_answer.elapsed() > PATIENCE => {
                    let _ = stop.send(Some(format!(
                        "the coordinator did not answer for {} s: {e:#}",
                        PATIENCE.as_secs()
                    )));
                    return;
                }
                Err(e) => tracing::warn!("heartbeat failed: {e:#}"),
            }
        }
    });
    abort
}

#[cfg(test)]
mod tests {
    use super::*;

    #[tokio::test]
    async fn work_runs_to_its_end_until_the_run_stops() {
        let (stop, abort) = Abort::channel();
        assert!(abort.check().is_ok());
        assert_eq!(abort.guard(async { Ok(7) }).await.unwrap(), 7);
        stop.send(Some("rank 1 failed".into())).unwrap();
        let err = abort.check().unwrap_err().to_string();
        assert_eq!(err, "the run was stopped: rank 1 failed");
    }

    #[tokio::test]
    async fn a_stop_interrupts_work_that_would_wait_forever() {
        let (stop, abort) = Abort::channel();
        let waiting = tokio::spawn({
            let abort = abort.clone();
            async move { abort.guard(std::future::pending::<Result<()>>()).await }
        });
        stop.send(Some("interrupted".into())).unwrap();
        let err = waiting.await.unwrap().unwrap_err().to_string();
        assert_eq!(err, "the run was stopped: interrupted");
    }
}
