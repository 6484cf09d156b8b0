//! PyTorch checkpoints (`.pth`, `.pt`) read straight into [`NamedTensors`], no Python step.
//!
//! The file is parsed by burn-store's PyTorch reader (zip format of PyTorch 1.6+, and the
//! legacy and tar formats it also knows). What comes out is the representation
//! [`crate::weights::read_safetensors`] gives: every tensor as an f32 [`TensorData`] under its
//! state-dict name, so either file feeds the same loaders.
//!
//! # Which tensors, under which names
//!
//! - **Top-level key.** If the file's root dictionary has an entry `state_dict` that is a
//!   dictionary holding at least one tensor, only that entry is read; failing that, the same
//!   for `model` (official MPViT and Swin checkpoints are `{'model': state_dict, ...}`).
//!   Otherwise the whole file is the state dict. `state_dict` is tried first because training
//!   checkpoints that carry both name the weights so; nothing else beside the chosen entry
//!   (optimizer state, epoch) is read.
//! - **Nesting.** Dictionaries inside the chosen one are flattened with `.`, as PyTorch names
//!   parameters of submodules.
//! - **Non-tensor entries** (Monodepth2's `height`, `width`, `use_stereo`) are skipped.
//! - **`module.`** (what `nn.DataParallel` puts before every name) is stripped once from the
//!   front of each name; two names that become equal are an error rather than a silent overwrite.
//! - **Dtypes.** f32 as is; f64, f16 and bf16 converted to f32 (f16/bf16 exactly); integer and
//!   boolean tensors (`num_batches_tracked`, Swin's `relative_position_index`) as f32 too, which
//!   is exact for the small integers they hold.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use burn::tensor::{DType, TensorData};
use burn_store::TensorSnapshot;
use burn_store::pytorch::{PytorchError, PytorchReader};

use crate::weights::NamedTensors;

/// Top-level entries that hold the state dict, in the order they are tried.
const STATE_DICT_KEYS: [&str; 2] = ["state_dict", "model"];

/// The prefix `nn.DataParallel` / `DistributedDataParallel` put before every name.
const DATA_PARALLEL_PREFIX: &str = "module.";

/// Why a PyTorch checkpoint could not be read.
#[derive(Debug, thiserror::Error)]
pub enum PthError {
    /// The file does not exist or cannot be opened.
    #[error("cannot read {path}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The I/O error.
        source: std::io::Error,
    },
    /// The file is not a PyTorch checkpoint the reader understands.
    #[error("{path} is not a readable PyTorch checkpoint: {source}")]
    Format {
        /// The file.
        path: PathBuf,
        /// The reader's error.
        source: PytorchError,
    },
    /// The checkpoint holds no tensors at all (a whole pickled model, an empty dict).
    #[error("{path} holds no tensors")]
    Empty {
        /// The file.
        path: PathBuf,
    },
    /// One tensor's data could not be loaded or has a dtype that does not convert to f32.
    #[error("{path}: tensor `{name}`: {reason}")]
    Tensor {
        /// The file.
        path: PathBuf,
        /// The tensor's name in the file.
        name: String,
        /// What went wrong.
        reason: String,
    },
    /// Two names became equal once `module.` was stripped.
    #[error("{path}: `{name}` appears both with and without the `module.` prefix")]
    DuplicateName {
        /// The file.
        path: PathBuf,
        /// The name after stripping.
        name: String,
    },
}

/// Read every tensor of a PyTorch checkpoint as f32, named as its state dict names them.
///
/// See the [module documentation](self) for the top-level key rule, `module.` stripping and
/// dtype conversion.
pub fn read_pth(path: &Path) -> Result<NamedTensors, PthError> {
    // The reader maps a missing file to a generic error; saying "cannot read" is clearer.
    std::fs::metadata(path).map_err(|source| PthError::Io {
        path: path.into(),
        source,
    })?;
    let snapshots = state_dict_snapshots(path)?;
    if snapshots.is_empty() {
        return Err(PthError::Empty { path: path.into() });
    }
    let mut out = NamedTensors::new();
    for (name, snapshot) in snapshots {
        let data = to_f32(&snapshot).map_err(|reason| PthError::Tensor {
            path: path.into(),
            name: name.clone(),
            reason,
        })?;
        let stripped = name
            .strip_prefix(DATA_PARALLEL_PREFIX)
            .unwrap_or(&name)
            .to_string();
        if out.insert(stripped.clone(), data).is_some() {
            return Err(PthError::DuplicateName {
                path: path.into(),
                name: stripped,
            });
        }
    }
    Ok(out)
}

/// The tensors of the entry the top-level key rule picks (still lazy: no data read yet).
fn state_dict_snapshots(path: &Path) -> Result<HashMap<String, TensorSnapshot>, PthError> {
    let format = |source| PthError::Format {
        path: path.into(),
        source,
    };
    for key in STATE_DICT_KEYS {
        // The reader only says "not found or not a dictionary" through `KeyNotFound`; any other
        // error is the file itself being unreadable and is reported as such.
        match PytorchReader::with_top_level_key(path, key) {
            Ok(reader) if !reader.is_empty() => return Ok(reader.into_tensors()),
            Ok(_) | Err(PytorchError::KeyNotFound(_)) => {}
            Err(e) => return Err(format(e)),
        }
    }
    PytorchReader::new(path)
        .map(PytorchReader::into_tensors)
        .map_err(format)
}

/// Load one tensor's data and convert it to f32 in the layout `read_safetensors` produces.
fn to_f32(snapshot: &TensorSnapshot) -> Result<TensorData, String> {
    let data = snapshot.to_data().map_err(|e| e.to_string())?;
    let values: Vec<f32> = match data.dtype {
        DType::F32 | DType::F64 | DType::F16 | DType::BF16 => data.iter::<f32>().collect(),
        DType::I64 | DType::I32 | DType::I16 | DType::I8 => data.iter::<f32>().collect(),
        DType::U64 | DType::U32 | DType::U16 | DType::U8 => data.iter::<f32>().collect(),
        DType::Bool(_) => data.iter::<bool>().map(f32::from).collect(),
        other => return Err(format!("dtype {other:?} does not convert to f32")),
    };
    Ok(TensorData::new(values, data.shape.clone()))
}
