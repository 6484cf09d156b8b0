//! Disparity of any picture at its own resolution, as Monodepth2's `test_simple.py`: the image
//! resized to the network's input, its scaled disparity resized back bilinearly
//! (`F.interpolate(mode="bilinear", align_corners=False)`).
//!
//! `test_simple.py` resizes the sigmoid output and scales it afterwards; here the scaled
//! disparity is resized. Bilinear weights sum to one, so the two orders agree to rounding, and
//! this way the split path's forward pass ([`predict_batch`]) serves both.
//!
//! The offsets of offset refinement stay at the network's resolution: they are distances in
//! its output's pixels, which a resize would not rescale.

use std::path::PathBuf;

use burn::tensor::backend::Backend;
use burn::tensor::{Tensor, TensorData};
use rayon::prelude::*;

use crate::predict::{DepthRange, PredictError, check_input_size, load_image, predict_batch};
use data::npy::Array;
use model::nets::DepthNet;
use model::resize::resize_bilinear;

/// What the network gives for one picture.
pub struct Picture {
    /// The scaled disparity `[H, W]` at the picture's own resolution.
    pub disp: Array,
    /// The decoder's full-resolution offsets `[2, height, width]` at the network's input size
    /// (x then y, in its output's pixels), when asked for and the network refines.
    pub offsets: Option<Array>,
}

/// One [`Picture`] per path, in order; an image that cannot be read is an error in its slot
/// and leaves the others alone. `size` is the network's input `(height, width)`; the whole
/// call fails only if the encoder cannot take it. The disparities span `depth_range`.
/// `offsets` asks for the decoder's offsets too (none come from a network without offset
/// refinement).
pub fn predict_pictures<B: Backend>(
    net: &DepthNet<B>,
    device: &B::Device,
    paths: &[PathBuf],
    (height, width): (usize, usize),
    depth_range: DepthRange,
    post_process: bool,
    offsets: bool,
) -> Result<Vec<Result<Picture, PredictError>>, PredictError> {
    check_input_size(height, width)?;
    let mut loaded: Vec<_> = paths
        .par_iter()
        .map(|path| load_image(path, height, width))
        .collect();
    let mut batch = Vec::new();
    for (input, _) in loaded.iter_mut().flatten() {
        batch.append(input);
    }
    let plane = height * width;
    let size = (height, width);
    let prediction = (!batch.is_empty())
        .then(|| predict_batch(net, device, batch, size, depth_range, post_process, offsets));
    let (disps, offset_maps) = match &prediction {
        Some(p) => (&p.disps[..], p.offsets.as_deref()),
        None => (&[][..], None),
    };
    let mut maps = disps.chunks_exact(plane);
    let mut offset_maps = offset_maps.map(|o| o.chunks_exact(2 * plane));
    Ok(loaded
        .into_iter()
        .map(|image| {
            let (_, original) = image?;
            let disp = maps.next().expect("one map per readable image");
            let offsets = offset_maps.as_mut().map(|maps| {
                let map = maps.next().expect("offsets per readable image");
                Array::new(vec![2, height, width], map.to_vec())
            });
            Ok(Picture {
                disp: resize_to::<B>(disp, (height, width), original, device),
                offsets,
            })
        })
        .collect::<Vec<_>>())
}

/// `disp` (`from`, row-major) resized to `to` with the networks' own PyTorch-exact bilinear
/// resize, on the device that ran the network.
fn resize_to<B: Backend>(
    disp: &[f32],
    from: (usize, usize),
    to: (usize, usize),
    device: &B::Device,
) -> Array {
    let map = Tensor::<B, 4>::from_data(
        TensorData::new(disp.to_vec(), [1, 1, from.0, from.1]),
        device,
    );
    let resized = resize_bilinear(map, [to.0, to.1], false)
        .into_data()
        .convert::<f32>()
        .into_vec()
        .expect("f32 disparities");
    Array::new(vec![to.0, to.1], resized)
}
