//! A point of a run between two optimiser steps, as checkpoints and resumes name it.

/// The epoch under way (0-based) and its steps done. Ordered as the run passes them; the end
/// of epoch e is the start of epoch e + 1.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord)]
pub struct Mark {
    pub epoch: usize,
    pub steps: u64,
}

impl Mark {
    pub fn epoch_start(epoch: usize) -> Self {
        Mark { epoch, steps: 0 }
    }
}
