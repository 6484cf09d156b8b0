//! The tensors of a weights folder ([`config::weights_folder`] finds what it holds: a
//! checkpoint of this project or Monodepth2's model), read and loaded into networks.

use std::path::Path;

use burn::tensor::backend::Backend;
use config::MonodepthConfig;
use config::checkpoint_files::WEIGHTS;
use config::weights_folder::{FolderKind, MONODEPTH2_PARTS, WeightsFolder, WeightsFolderError};

use crate::nets::Monodepth;
use crate::weights::{
    NamedTensors, WeightsError, apply_named, monodepth2_key, pose_encoder_from_depth_encoder,
    read_safetensors, read_weights,
};

/// Why a folder's weights cannot be loaded into networks.
#[derive(Debug, thiserror::Error)]
pub enum LoadError {
    /// The folder holds no weights, or not these networks'.
    #[error(transparent)]
    Folder(#[from] WeightsFolderError),
    /// A weights file cannot be read or does not fit the networks.
    #[error(transparent)]
    Weights(#[from] WeightsError),
}

/// Every tensor of the folder: a checkpoint's in this project's names, a Monodepth2 model's
/// as [`load_monodepth2`] takes them (each file's keys prefixed by its part).
pub fn tensors(folder: &WeightsFolder) -> Result<NamedTensors, WeightsError> {
    match &folder.kind {
        FolderKind::Checkpoint(_) => read_safetensors(&folder.dir.join(WEIGHTS)),
        FolderKind::Monodepth2(files) => {
            let mut merged = NamedTensors::new();
            for (part, file) in MONODEPTH2_PARTS.iter().zip(files) {
                let tensors = read_weights(file)?;
                merged.extend(tensors.into_iter().map(|(k, v)| (format!("{part}.{k}"), v)));
            }
            Ok(merged)
        }
    }
}

/// Loads every network of `model` from the folder `dir`, after checking that its
/// architecture is `wanted`'s (the one `model` was built from).
pub fn load<B: Backend>(
    dir: &Path,
    model: &mut Monodepth<B>,
    wanted: &MonodepthConfig,
) -> Result<(), LoadError> {
    let folder = WeightsFolder::open(dir)?;
    folder.check_fits(wanted)?;
    let tensors = tensors(&folder)?;
    match folder.kind {
        FolderKind::Checkpoint(_) => apply_named(model, tensors)?,
        FolderKind::Monodepth2(_) => load_monodepth2(model, tensors)?,
    }
    Ok(())
}

/// Load a Monodepth2-named state dict into the networks. Without `pose_encoder.*` keys the
/// pose encoder is derived from the depth encoder, as Monodepth2 builds it from ImageNet
/// weights.
pub fn load_monodepth2<B: Backend>(
    model: &mut Monodepth<B>,
    state_dict: NamedTensors,
) -> Result<(), WeightsError> {
    let mut mapped: NamedTensors = state_dict
        .into_iter()
        .filter_map(|(k, v)| Some((monodepth2_key(&k)?, v)))
        .collect();
    if !mapped.keys().any(|k| k.starts_with("pose.encoder.")) {
        pose_encoder_from_depth_encoder(&mut mapped, 2);
    }
    apply_named(model, mapped)
}
