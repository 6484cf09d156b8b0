//! Disparities of a trained depth network for the lines of a split, as Monodepth2's
//! `evaluate_depth.py` computes them: frame 0 of each line resized to the network's input
//! (Lanczos, as the loader), the scale-0 sigmoid output turned into a scaled disparity by
//! `disp_to_depth` over the depth range the network was trained with (Monodepth2's 0.1 to
//! 100 unless its checkpoint records another), optionally post-processed with the flipped
//! image.
//! [`load_image`] and [`predict_batch`] serve any image too (see [`crate::picture`]).

use std::path::{Path, PathBuf};

use burn::tensor::backend::Backend;
use burn::tensor::{Tensor, TensorData};
use rayon::prelude::*;

use super::{disp_to_depth, post_process_disparity};
use config::weights_folder::{FolderKind, WeightsFolder, WeightsFolderError};
use config::{LossConfig, MonodepthConfig};
use data::DataError;
use data::image_io::{read_rgb, resize_rgb, write_planar};
use data::kitti::{KittiRaw, SplitEntry};
use data::npy::Array;
use image::RgbImage;
use model::folder_weights;
use model::folder_weights::load_monodepth2;
use model::nets::{DepthNet, Monodepth};
use model::train::to_host;
use model::weights::{NamedTensors, WeightsError, apply_named, read_weights};

/// Lower end of Monodepth2's depth range for turning the sigmoid output into disparity, in
/// metres: the range of a bare weights file unless told otherwise.
pub const MIN_DEPTH: f32 = config::train_config::MIN_DEPTH as f32;
/// Upper end of Monodepth2's depth range for turning the sigmoid output into disparity, in
/// metres.
pub const MAX_DEPTH: f32 = config::train_config::MAX_DEPTH as f32;

/// The depths of sigmoid disparities 1 and 0 (Monodepth2's `--min_depth`, `--max_depth`):
/// prediction must use the range the network was trained with.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct DepthRange {
    /// Depth of disparity 1.
    pub min: f32,
    /// Depth of disparity 0.
    pub max: f32,
}

impl Default for DepthRange {
    /// Monodepth2's 0.1 to 100.
    fn default() -> Self {
        DepthRange {
            min: MIN_DEPTH,
            max: MAX_DEPTH,
        }
    }
}

impl DepthRange {
    /// The range `0 < min < max < infinity`; any other is refused.
    pub fn new(min: f32, max: f32) -> Result<Self, PredictError> {
        if !(min > 0.0 && min < max && max.is_finite()) {
            return Err(PredictError::DepthRange { min, max });
        }
        Ok(DepthRange { min, max })
    }

    /// The range a run trained with.
    pub fn of(loss: &LossConfig) -> Self {
        DepthRange {
            min: loss.min_depth as f32,
            max: loss.max_depth as f32,
        }
    }
}

/// Why disparities could not be predicted.
#[derive(Debug, thiserror::Error)]
pub enum PredictError {
    /// A split file or image cannot be read.
    #[error(transparent)]
    Data(#[from] DataError),
    /// The weights cannot be read or do not fit the network.
    #[error(transparent)]
    Weights(#[from] WeightsError),
    /// A weights folder cannot be read.
    #[error(transparent)]
    Folder(#[from] WeightsFolderError),
    /// Not `0 < min < max < infinity`.
    #[error("the depth range needs 0 < min < max (got min {min}, max {max})")]
    DepthRange {
        /// Depth of disparity 1.
        min: f32,
        /// Depth of disparity 0.
        max: f32,
    },
    /// The requested input size does not suit the encoder.
    #[error(
        "the depth network needs an input of at least 64 x 64 pixels, both multiples of 32 \
         (its encoder halves the image 5 times), not {width} x {height}"
    )]
    InputSize {
        /// Requested input height, in pixels.
        height: usize,
        /// Requested input width, in pixels.
        width: usize,
    },
    /// A split line's image exists neither as .jpg nor as .png.
    #[error("{}: no frame {frame} of `{folder}/{camera}` as .jpg or .png", root.display())]
    MissingImage {
        /// Root of the KITTI raw data.
        root: PathBuf,
        /// Drive folder of the line.
        folder: String,
        /// Frame index.
        frame: u32,
        /// Camera directory (`image_02` or `image_03`).
        camera: &'static str,
    },
}

/// What inference takes from a network's training besides its weights: a checkpoint records
/// it, a bare weights file is told it.
#[derive(Clone, Debug, PartialEq)]
pub struct Trained {
    /// Architecture of the network.
    pub model: MonodepthConfig,
    /// Input height it was trained at, in pixels.
    pub height: usize,
    /// Input width it was trained at, in pixels.
    pub width: usize,
    /// The depth range its disparities span.
    pub depth_range: DepthRange,
}

/// A trained network: how it was trained, and its weights.
pub struct Checkpoint {
    /// What it was trained with.
    pub trained: Trained,
    weights: NamedTensors,
}

/// Weight names of this project start with the network (`depth.encoder.`, `depth.mpvit.`,
/// `depth.swin.`); Monodepth2's state dicts (as converted for its released models) with
/// `encoder.` and `depth.decoder.`.
fn has_project_names(weights: &NamedTensors) -> bool {
    const OUR_ENCODERS: [&str; 3] = ["depth.encoder.", "depth.mpvit.", "depth.swin."];
    weights
        .keys()
        .any(|k| OUR_ENCODERS.iter().any(|prefix| k.starts_with(prefix)))
}

impl Checkpoint {
    /// `path` is a training checkpoint folder (`weights.safetensors` and `config.json`, as the
    /// coordinator writes them), which records how it was trained, or else a Monodepth2 model
    /// folder or a single weights file (safetensors or `.pth`, in this project's names or
    /// Monodepth2's), trained as `bare` says.
    pub fn read(path: &Path, bare: Trained) -> Result<Self, PredictError> {
        if !path.is_dir() {
            return Ok(Checkpoint {
                trained: bare,
                weights: read_weights(path)?,
            });
        }
        let folder = WeightsFolder::open(path)?;
        let trained = match &folder.kind {
            FolderKind::Checkpoint(config) => Trained {
                model: config.model.clone(),
                height: config.height,
                width: config.width,
                depth_range: DepthRange::of(&config.loss),
            },
            FolderKind::Monodepth2(_) => bare,
        };
        Ok(Checkpoint {
            trained,
            weights: folder_weights::tensors(&folder)?,
        })
    }

    /// The depth network with these weights, for inference (BatchNorm uses its statistics on a
    /// backend without autodiff).
    pub fn depth_net<B: Backend>(self, device: &B::Device) -> Result<DepthNet<B>, PredictError> {
        let mut model = Monodepth::<B>::init(&self.trained.model, device);
        if has_project_names(&self.weights) {
            apply_named(&mut model, self.weights)?;
        } else {
            load_monodepth2(&mut model, self.weights)?;
        }
        Ok(model.depth)
    }
}

/// The network input for one split line: planar `[3, height, width]` in [0, 1].
pub fn load_input(
    raw: &KittiRaw,
    entry: &SplitEntry,
    height: usize,
    width: usize,
) -> Result<Vec<f32>, PredictError> {
    let path = raw
        .find_image(&entry.folder, entry.frame.into(), entry.side)
        .ok_or_else(|| PredictError::MissingImage {
            root: raw.root.clone(),
            folder: entry.folder.clone(),
            frame: entry.frame,
            camera: entry.side.image_dir(),
        })?;
    Ok(load_image(&path, height, width)?.0)
}

/// The network input for any JPEG or PNG file: planar `[3, height, width]` in [0, 1] (Lanczos,
/// as the loader resizes), and the image's own `(height, width)`.
pub fn load_image(
    path: &Path,
    height: usize,
    width: usize,
) -> Result<(Vec<f32>, (usize, usize)), PredictError> {
    let original = read_rgb(path)?;
    let size = (original.height() as usize, original.width() as usize);
    Ok((planar_input(&original, height, width), size))
}

/// `image` as the network's input: resized to `height` x `width` (Lanczos, as the loader
/// resizes), planar `[3, height, width]` in [0, 1].
pub fn planar_input(image: &RgbImage, height: usize, width: usize) -> Vec<f32> {
    let resized = resize_rgb(image, width as u32, height as u32);
    let mut planar = vec![0.0; 3 * height * width];
    write_planar(&resized, &mut planar);
    planar
}

/// Mirrors each row of a stack of `h x w` planes.
fn flip_planes(data: &mut [f32], w: usize) {
    for row in data.chunks_exact_mut(w) {
        row.reverse();
    }
}

/// Refuses input sizes the encoder cannot take.
pub(crate) fn check_input_size(height: usize, width: usize) -> Result<(), PredictError> {
    if height < 64 || width < 64 || !height.is_multiple_of(32) || !width.is_multiple_of(32) {
        return Err(PredictError::InputSize { height, width });
    }
    Ok(())
}

/// What the network gives for a batch of `n` images.
pub struct BatchPrediction {
    /// Scaled disparities `[n, height, width]`, concatenated.
    pub disps: Vec<f32>,
    /// The decoder's full-resolution offsets `[n, 2, height, width]` (channel 0 along x,
    /// channel 1 along y, in pixels of the network's output) of the images as given, not of
    /// post-processing's mirrored pass; `None` unless asked for and the network refines.
    pub offsets: Option<Vec<f32>>,
}

/// The network on a batch of `n` planar `[3, height, width]` inputs, concatenated: their scaled
/// disparities over `depth_range` and, with `offsets`, the offsets the decoder computed on the
/// way (no extra pass). With `post_process` the batch runs with its mirror image and the two
/// disparities are blended as Monodepth2's `batch_post_process_disparity`.
pub fn predict_batch<B: Backend>(
    net: &DepthNet<B>,
    device: &B::Device,
    mut batch: Vec<f32>,
    (height, width): (usize, usize),
    depth_range: DepthRange,
    post_process: bool,
    offsets: bool,
) -> BatchPrediction {
    let plane = height * width;
    let n = batch.len() / (3 * plane);
    if post_process {
        // Monodepth2 runs the batch and its mirror image together.
        let mut mirrored = batch.clone();
        flip_planes(&mut mirrored, width);
        batch.extend(mirrored);
    }
    let rows = batch.len() / (3 * plane);
    let images =
        Tensor::<B, 4>::from_data(TensorData::new(batch, [rows, 3, height, width]), device);
    let mut out = net.forward(images);
    let offsets = (offsets && !out.offsets.is_empty())
        .then(|| to_host(out.offsets.swap_remove(0).narrow(0, 0, n).flatten(0, 3)));
    let mut disp = to_host(out.disps.swap_remove(0).flatten(0, 3));
    for d in disp.iter_mut() {
        *d = disp_to_depth(*d, depth_range.min, depth_range.max).0;
    }
    if post_process {
        let (left, right) = disp.split_at_mut(n * plane);
        flip_planes(right, width);
        disp = left
            .chunks_exact(plane)
            .zip(right.chunks_exact(plane))
            .flat_map(|(l, r)| post_process_disparity(l, r, height, width))
            .collect();
    }
    BatchPrediction {
        disps: disp,
        offsets,
    }
}

/// The network input of image `i` at `(height, width)`: planar `[3, height, width]` in [0, 1].
pub type LoadInput<'a> =
    dyn Fn(usize, (usize, usize)) -> Result<Vec<f32>, PredictError> + Sync + 'a;

/// Scaled disparities `[N, height, width]` over `depth_range` for images `0..count`, as `load`
/// gives them, in order, in batches of `batch_size`; `progress` is called once per batch with
/// the number of images done.
#[allow(clippy::too_many_arguments)]
pub fn predict_disparities<B: Backend>(
    net: &DepthNet<B>,
    device: &B::Device,
    count: usize,
    load: &LoadInput,
    (height, width): (usize, usize),
    depth_range: DepthRange,
    batch_size: usize,
    post_process: bool,
    progress: &dyn Fn(usize),
) -> Result<Array, PredictError> {
    check_input_size(height, width)?;
    let size = (height, width);
    let mut out = Vec::with_capacity(count * height * width);
    let indices: Vec<usize> = (0..count).collect();
    for chunk in indices.chunks(batch_size.max(1)) {
        let inputs: Vec<Vec<f32>> = chunk
            .par_iter()
            .map(|&i| load(i, size))
            .collect::<Result<_, _>>()?;
        let batch = inputs.concat();
        let prediction = predict_batch(net, device, batch, size, depth_range, post_process, false);
        out.extend(prediction.disps);
        progress(chunk.len());
    }
    Ok(Array::new(vec![count, height, width], out))
}
