//! Re-forming a failed ring (`--max-restarts`): where this rank stands, the donor's state,
//! the new ring.

use std::time::Instant;

use allreduce::{Ring, RingError};
use anyhow::{Context, Result};
use burn::tensor::backend::AutodiffBackend;
use proto::{BlobKind, RecoverReply, RecoverRequest};

use super::{Trainer, epoch_blob};

/// The ring failed in an all-reduce: a peer died or stalled.
#[derive(Debug, thiserror::Error)]
#[error("{what}: {source}")]
pub(super) struct RingFailed {
    pub(super) what: String,
    #[source]
    pub(super) source: RingError,
}

impl<B: AutodiffBackend> Trainer<'_, B> {
    /// After `failed`: reports where this rank stands, waits for the ring to re-form,
    /// donates or loads the state as the coordinator says, and joins the new ring. Returns
    /// where the run goes on: the step after the last every replica completed.
    pub(super) fn recover(&mut self, failed: RingFailed) -> Result<(usize, usize)> {
        tracing::warn!("rank {}: {failed:#}; re-forming the ring", self.rank);
        let started = Instant::now();
        // Out of the broken ring, and ready for the next before anyone may dial it.
        self.ring = Ring::single();
        self.replica.set_running_stats_host(&self.agreed_stats)?;
        self.join.hold(self.block.runtime);
        let progress = *self.progress.lock().expect("no panics under the lock");
        let reply = self.block.on(self.session.recover(RecoverRequest {
            rank: self.rank as u32,
            generation: self.generation,
            epoch: progress.epoch,
            // The steps done: a step in flight, or the checkpoint after them.
            step: progress.step,
            global_step: self.global_step,
        }))?;
        self.take_state(&reply)?;
        self.join.reform(&reply);
        self.ring = self.join.connect(self.block.runtime, &self.block.abort)?;
        self.generation = reply.generation;
        self.global_step = reply.global_step;
        tracing::info!(
            "rank {}: ring generation {} formed in {:.2} s; on from step {} of epoch {}",
            self.rank,
            reply.generation,
            started.elapsed().as_secs_f64(),
            reply.step + 1,
            reply.epoch + 1
        );
        Ok((reply.epoch as usize, reply.step as usize))
    }

    /// Uploads this rank's state when it donates; loads the donor's when behind.
    fn take_state(&mut self, reply: &RecoverReply) -> Result<()> {
        let id = |kind| epoch_blob(kind, reply.generation as usize, 0);
        if reply.donate {
            let session = &mut self.session;
            let (weights, optimizer) = (self.replica.state_bytes(), self.replica.optimizer_bytes());
            self.block
                .on(session.put_blob(id(BlobKind::RecoveryWeights), weights))?;
            self.block
                .on(session.put_blob(id(BlobKind::RecoveryOptimizer), optimizer))?;
        }
        if reply.load_state {
            let weights = self
                .block
                .on(self.session.get_blob(id(BlobKind::RecoveryWeights)))?;
            let optimizer = self
                .block
                .on(self.session.get_blob(id(BlobKind::RecoveryOptimizer)))?;
            self.replica
                .load_state_bytes(&weights)
                .context("loading the donor's weights")?;
            self.replica
                .load_optimizer_bytes(&optimizer)
                .context("loading the donor's optimizer state")?;
            self.agreed_stats = self.replica.running_stats_host();
        }
        Ok(())
    }
}
