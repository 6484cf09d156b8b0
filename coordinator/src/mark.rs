//! Points of a run between two optimiser steps, as checkpoints, resumes and re-formed rings
//! name them.

/// The epoch under way (0-based) and its steps done. Ordered as the run passes them; the end
/// of epoch e is the start of epoch e + 1.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord)]
pub struct Mark {
    pub epoch: usize,
    pub step: u64,
}

impl Mark {
    pub fn epoch_start(epoch: usize) -> Self {
        Mark { epoch, step: 0 }
    }
}

/// A [`Mark`] and the optimiser steps since the run began that reached it: the one does not
/// give the other, as a resumed run's epochs may be of another length than its first start's.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Point {
    pub epoch: usize,
    pub step: u64,
    pub global_step: u64,
}

impl Point {
    /// The run's beginning.
    pub const ORIGIN: Point = Point {
        epoch: 0,
        step: 0,
        global_step: 0,
    };

    pub fn mark(self) -> Mark {
        Mark {
            epoch: self.epoch,
            step: self.step,
        }
    }
}
