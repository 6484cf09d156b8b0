//! The folder a run's weights start from ([`TrainConfig::load_weights`], Monodepth2's
//! `--load_weights_folder`), and the folders prediction reads: a checkpoint of this project
//! (`checkpoints/epoch-NNNN/`) or a model as Monodepth2's `save_model` writes it. What a
//! folder holds is found here; the `model` crate reads its tensors into networks.
//!
//! Every network's weights come from the folder; an optimizer state beside them
//! ([`OPTIMIZER`], Monodepth2's `adam.pth`) is not read: fine-tuning starts AdamW afresh, as
//! Monodepth2 does when the folder has no `adam.pth`.
//!
//! [`TrainConfig::load_weights`]: crate::TrainConfig::load_weights

use std::path::{Path, PathBuf};

use crate::architecture::{Decoder, MonodepthConfig};
use crate::checkpoint_files::{CONFIG, OPTIMIZER, WEIGHTS};
use crate::train_config::{TeacherWeights, TrainConfig};

/// Monodepth2's four networks, each saved by `save_model` as `NAME.pth`; their keys are read
/// as `NAME.` + the state dict's key, the names the `model` crate's `load_monodepth2` maps.
pub const MONODEPTH2_PARTS: [&str; 4] = ["encoder", "depth", "pose_encoder", "pose"];
/// The extensions a Monodepth2 part is looked for under, in order: the `.pth` Monodepth2
/// writes, then safetensors under the same keys (a converted model).
const MONODEPTH2_EXTENSIONS: [&str; 2] = ["pth", "safetensors"];
/// Optimizer states a folder may hold, which fine-tuning does not use.
const OPTIMIZER_FILES: [&str; 2] = [OPTIMIZER, "adam.pth"];

/// What a weights folder holds.
#[derive(Debug, Clone, PartialEq)]
pub enum FolderKind {
    /// A checkpoint of this project, with the configuration it was trained with.
    Checkpoint(Box<TrainConfig>),
    /// Monodepth2's `encoder`, `depth`, `pose_encoder` and `pose` files, in that order.
    Monodepth2(Vec<PathBuf>),
}

/// A folder of weights, its files found.
#[derive(Debug, Clone, PartialEq)]
pub struct WeightsFolder {
    /// The folder.
    pub dir: PathBuf,
    /// What it holds.
    pub kind: FolderKind,
}

/// Why a weights folder cannot be used.
#[derive(Debug, thiserror::Error)]
pub enum WeightsFolderError {
    /// The path is no folder.
    #[error("{} is not a folder", .0.display())]
    NotAFolder(PathBuf),
    /// The folder holds neither kind of weights.
    #[error(
        "{} holds neither a checkpoint ({WEIGHTS} and {CONFIG}) nor \
         Monodepth2's weights (encoder.pth, depth.pth, pose_encoder.pth and pose.pth){}",
        dir.display(),
        missing_list(missing)
    )]
    Unrecognised {
        /// The folder.
        dir: PathBuf,
        /// The files of Monodepth2's model it lacks, when it has some of them.
        missing: Vec<String>,
    },
    /// The checkpoint's `config.json` cannot be read.
    #[error("cannot read the training configuration {}: {message}", path.display())]
    Config {
        /// The file.
        path: PathBuf,
        /// Why.
        message: String,
    },
    /// The folder's networks are not the run's.
    #[error("{} holds a {found}; this run trains a {wanted}", dir.display())]
    Architecture {
        /// The folder.
        dir: PathBuf,
        /// Its architecture, in words.
        found: String,
        /// The run's.
        wanted: String,
    },
}

fn missing_list(missing: &[String]) -> String {
    match missing.is_empty() {
        true => String::new(),
        false => format!(" (missing {})", missing.join(", ")),
    }
}

impl WeightsFolder {
    /// Finds what `dir` holds: a checkpoint when it has [`WEIGHTS`] and
    /// [`CONFIG`] (whose configuration is read), else Monodepth2's model when every
    /// one of [`MONODEPTH2_PARTS`] is there.
    pub fn open(dir: &Path) -> Result<Self, WeightsFolderError> {
        if !dir.is_dir() {
            return Err(WeightsFolderError::NotAFolder(dir.into()));
        }
        let config_path = dir.join(CONFIG);
        let kind = if dir.join(WEIGHTS).is_file() && config_path.is_file() {
            FolderKind::Checkpoint(Box::new(read_config(&config_path)?))
        } else {
            FolderKind::Monodepth2(monodepth2_parts(dir)?)
        };
        Ok(WeightsFolder {
            dir: dir.into(),
            kind,
        })
    }

    /// Refuses a folder whose networks are not `wanted`'s, naming both architectures. A
    /// Monodepth2 model is a ResNet encoder with Monodepth2's decoder; which ResNet, the
    /// shapes tell when it loads.
    pub fn check_fits(&self, wanted: &MonodepthConfig) -> Result<(), WeightsFolderError> {
        let found = match &self.kind {
            FolderKind::Checkpoint(config) => config.model.describe(),
            FolderKind::Monodepth2(_) => {
                let monodepth2 = wanted.depth_resnet_layers().is_some()
                    && wanted.decoder == Decoder::Monodepth2
                    && !wanted.offset_refinement;
                if monodepth2 {
                    return Ok(());
                }
                "Monodepth2 model (a ResNet encoder, monodepth2 decoder)".to_string()
            }
        };
        if found == wanted.describe() {
            return Ok(());
        }
        Err(WeightsFolderError::Architecture {
            dir: self.dir.clone(),
            found,
            wanted: wanted.describe(),
        })
    }

    /// The files its weights are read from: the checkpoint's [`WEIGHTS`], or Monodepth2's
    /// parts in [`MONODEPTH2_PARTS`]' order.
    pub fn files(&self) -> Vec<PathBuf> {
        match &self.kind {
            FolderKind::Checkpoint(_) => vec![self.dir.join(WEIGHTS)],
            FolderKind::Monodepth2(parts) => parts.clone(),
        }
    }

    /// SHA-256 of [`files`](Self::files)' bytes one after the other, as hex: what a frozen
    /// teacher is recorded with ([`TeacherWeights`]).
    pub fn sha256(&self) -> std::io::Result<String> {
        use sha2::{Digest, Sha256};
        let mut hasher = Sha256::new();
        for path in self.files() {
            let mut file = std::fs::File::open(&path)?;
            std::io::copy(&mut file, &mut hasher)?;
        }
        Ok(format!("{:x}", hasher.finalize()))
    }

    /// The optimizer state the folder holds, if any: not used, which whoever starts the run
    /// says.
    pub fn unused_optimizer(&self) -> Option<PathBuf> {
        OPTIMIZER_FILES
            .iter()
            .map(|name| self.dir.join(name))
            .find(|path| path.is_file())
    }
}

/// Why a frozen teacher's folder cannot be used.
#[derive(Debug, thiserror::Error)]
pub enum TeacherError {
    /// The folder holds no weights.
    #[error(transparent)]
    Folder(#[from] WeightsFolderError),
    /// Its weight files cannot be read.
    #[error("cannot read its weights: {error}")]
    Unreadable {
        /// Why.
        error: std::io::Error,
    },
    /// The folder no longer holds the weights the run began with.
    #[error(
        "its weights changed since the run began (SHA-256 {found}, recorded {recorded}): a \
         frozen teacher stays the one the run started with"
    )]
    Changed {
        /// The digest the run recorded.
        recorded: String,
        /// The digest of what it holds now.
        found: String,
    },
}

impl TeacherWeights {
    /// The teacher in `dir`, recorded with the digest of its weight files.
    pub fn record(dir: &Path) -> Result<Self, TeacherError> {
        let folder = WeightsFolder::open(dir)?;
        let sha256 = folder
            .sha256()
            .map_err(|error| TeacherError::Unreadable { error })?;
        Ok(TeacherWeights {
            folder: dir.to_path_buf(),
            sha256,
        })
    }

    /// The recorded folder, opened, refused unless its weight files still have the recorded
    /// digest: what a run that records a frozen teacher checks whenever it starts.
    pub fn verify(&self) -> Result<WeightsFolder, TeacherError> {
        let found = TeacherWeights::record(&self.folder)?;
        if found.sha256 != self.sha256 {
            return Err(TeacherError::Changed {
                recorded: self.sha256.clone(),
                found: found.sha256,
            });
        }
        Ok(WeightsFolder::open(&self.folder)?)
    }
}

fn read_config(path: &Path) -> Result<TrainConfig, WeightsFolderError> {
    std::fs::read_to_string(path)
        .map_err(|e| e.to_string())
        .and_then(|json| TrainConfig::from_recorded_json(&json).map_err(|e| e.to_string()))
        .map_err(|message| WeightsFolderError::Config {
            path: path.into(),
            message,
        })
}

/// Each of Monodepth2's parts in `dir`, under the first extension it has; the folder is
/// refused, naming what it lacks, unless all are there.
fn monodepth2_parts(dir: &Path) -> Result<Vec<PathBuf>, WeightsFolderError> {
    let found: Vec<Option<PathBuf>> = MONODEPTH2_PARTS
        .iter()
        .map(|part| {
            MONODEPTH2_EXTENSIONS
                .iter()
                .map(|ext| dir.join(format!("{part}.{ext}")))
                .find(|path| path.is_file())
        })
        .collect();
    if found.iter().all(Option::is_some) {
        return Ok(found.into_iter().flatten().collect());
    }
    let some_found = found.iter().any(Option::is_some);
    let missing = MONODEPTH2_PARTS
        .iter()
        .zip(&found)
        .filter(|(_, path)| path.is_none() && some_found)
        .map(|(part, _)| format!("{part}.pth"))
        .collect();
    Err(WeightsFolderError::Unrecognised {
        dir: dir.into(),
        missing,
    })
}
