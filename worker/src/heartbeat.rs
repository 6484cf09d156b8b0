//! The heartbeat: tells the coordinator where this worker is every few seconds, and turns its
//! "stop" (or its silence) into an [`Abort`] that interrupts whatever the trainer waits on.

use std::future::Future;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use anyhow::{Result, anyhow};
use proto::Progress;
use tokio::sync::watch;
use tokio::time::MissedTickBehavior;

use crate::session::{Session, seconds};

const INTERVAL: Duration = Duration::from_secs(2);
/// How long the trainer may take to stop once the run is stopped before the process exits
/// without it: it is deaf to the abort only inside the computation of a step, which a GPU's
/// first (kernels compiled and tuned) stretches to minutes.
const GRACE: Duration = Duration::from_secs(30);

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

/// Starts the heartbeat task of `rank`; the coordinator counts as lost after `patience`
/// without an answer.
pub fn start(
    session: Session,
    rank: u32,
    progress: Arc<Mutex<Progress>>,
    patience: Duration,
) -> Abort {
    let (stop, abort) = Abort::channel();
    tokio::spawn(async move {
        let reason = beat(session, rank, progress, patience).await;
        let _ = stop.send(Some(reason.clone()));
        exit_unless_stopped_within(GRACE, reason);
    });
    abort
}

/// Heartbeats until the coordinator says stop or stays silent for `patience`; returns why.
async fn beat(
    mut session: Session,
    rank: u32,
    progress: Arc<Mutex<Progress>>,
    patience: Duration,
) -> String {
    let mut last_answer = Instant::now();
    let mut tick = tokio::time::interval(INTERVAL);
    // After a call that waited out its deadline, beat again at once, not in a burst.
    tick.set_missed_tick_behavior(MissedTickBehavior::Delay);
    loop {
        tick.tick().await;
        let request = progress
            .lock()
            .expect("no panics under the lock")
            .heartbeat(rank);
        // A hung coordinator never answers: the call may wait only for the patience left.
        let left = patience.saturating_sub(last_answer.elapsed());
        match session.heartbeat(request, left).await {
            Ok(reply) if reply.stop => return reply.reason,
            Ok(_) => last_answer = Instant::now(),
            Err(e) if last_answer.elapsed() >= patience => {
                return format!(
                    "the coordinator did not answer for {} (--heartbeat-patience): {e:#}",
                    seconds(patience)
                );
            }
            Err(e) => tracing::warn!("heartbeat failed: {e:#}"),
        }
    }
}

/// Ends the process after `grace` unless it ended by itself: the trainer may be deep in a
/// step's computation, where no abort reaches it, and a stopped run must not keep a
/// device busy (nor its peers waiting) for minutes.
fn exit_unless_stopped_within(grace: Duration, reason: String) {
    std::thread::spawn(move || {
        std::thread::sleep(grace);
        eprintln!(
            "error: {reason} (the trainer did not stop within {} s of it; exiting)",
            grace.as_secs()
        );
        std::process::exit(1);
    });
}

#[cfg(test)]
mod tests {
    use proto::Phase;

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
    async fn a_coordinator_that_never_answers_is_given_up_after_the_patience() {
        use crate::session::tests::{session_with, silent_coordinator};
        let url = silent_coordinator();
        let minute = Duration::from_secs(60);
        let session = session_with(&url, minute, minute).await;
        let progress = Arc::new(Mutex::new(Progress {
            phase: Phase::Training,
            epoch: 0,
            step: 0,
        }));
        let patience = Duration::from_millis(500);
        let started = Instant::now();
        let reason = beat(session, 0, progress, patience).await;
        // Each call waits only for the patience left, not for --rpc-timeout's minute.
        assert!(started.elapsed() < Duration::from_secs(3), "{reason}");
        assert!(
            reason.starts_with("the coordinator did not answer for 500 ms (--heartbeat-patience)"),
            "{reason}"
        );
        assert!(
            reason.contains(&format!("the coordinator at {url}")),
            "{reason}"
        );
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
