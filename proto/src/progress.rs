//! Where a worker stands, as its heartbeat tells the coordinator.

use crate::{HeartbeatRequest, Phase};

/// A worker's phase and its place in the run: what it sets as it trains, what its
/// heartbeats carry, what the coordinator watches for a stall.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Progress {
    /// What it is doing.
    pub phase: Phase,
    /// 0-based, as on the wire.
    pub epoch: u32,
    /// Steps of `epoch` done.
    pub step: u64,
}

impl Progress {
    /// The heartbeat of `rank` at this progress.
    pub fn heartbeat(self, rank: u32) -> HeartbeatRequest {
        HeartbeatRequest {
            rank,
            phase: self.phase as i32,
            epoch: self.epoch,
            step: self.step,
        }
    }

    /// The progress a heartbeat reports (a phase of another version is `Unspecified`).
    pub fn of(request: &HeartbeatRequest) -> Progress {
        Progress {
            phase: Phase::try_from(request.phase).unwrap_or(Phase::Unspecified),
            epoch: request.epoch,
            step: request.step,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_heartbeat_carries_the_progress_it_was_made_of() {
        let progress = Progress {
            phase: Phase::Training,
            epoch: 2,
            step: 7,
        };
        let request = progress.heartbeat(3);
        assert_eq!(request.rank, 3);
        assert_eq!(Progress::of(&request), progress);
        let unknown = HeartbeatRequest {
            phase: 99,
            ..request
        };
        assert_eq!(Progress::of(&unknown).phase, Phase::Unspecified);
    }
}
