//! What a monodist run is, as plain data: the training configuration the coordinator owns and
//! every checkpoint records, the networks' architecture as choices, the backend a command line
//! names, where the encoders' ImageNet weights come from, and the files of weights folders and
//! checkpoints.
//!
//! Nothing here knows a tensor: the control plane (the coordinator) reads and checks a run
//! without compiling burn or a backend; the `model` crate builds and trains what this
//! describes.

pub mod architecture;
pub mod backend_kind;
pub mod checkpoint_files;
pub mod pretrained_urls;
pub mod train_config;
pub mod variant;
pub mod weights_folder;

pub use architecture::{ArchitectureError, Decoder, Encoder, MonodepthConfig};
pub use backend_kind::{BackendError, BackendKind, ConvEngine};
pub use train_config::{
    AllreduceDtype, LossConfig, LossConfigError, LrSchedule, MaskKind, Method, MethodConfig,
    MethodConfigError, MvcSources, OptimizerConfig, Precision, TeacherWeights, TrainConfig,
};
pub use variant::{
    CheckTest, DepthSampling, DistillMean, StepRules, TeacherFrames, TeacherNorm, Variant,
};
