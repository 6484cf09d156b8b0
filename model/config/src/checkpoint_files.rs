//! The names of a checkpoint folder's files: the coordinator writes and verifies them, a run
//! fine-tunes from them ([`crate::weights_folder`]), prediction reads them.

/// The student's weights and BatchNorm statistics, in this project's parameter names.
pub const WEIGHTS: &str = "weights.safetensors";
/// AdamW's moments and step.
pub const OPTIMIZER: &str = "optimizer.safetensors";
/// The [`TrainConfig`](crate::TrainConfig) of the run, which records the architecture.
pub const CONFIG: &str = "config.json";
/// The position in the run (epoch, steps, seed) and the digest of the agreed weights.
pub const STATE: &str = "state.json";
/// The epoch's mean losses and throughput.
pub const METRICS: &str = "metrics.json";
/// The SHA-256 of each other file, as `sha256sum` writes them.
pub const MANIFEST: &str = "MANIFEST";
/// The epoch's teacher, in a checkpoint inside an epoch that distils.
pub const TEACHER: &str = "teacher.safetensors";
