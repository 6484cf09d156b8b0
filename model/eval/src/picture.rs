//! Disparity of any picture at its own resolution, as Monodepth2's `test_simple.py`: the image
//! resized to the network's input, its scaled disparity resized back bilinearly
//! (`F.interpolate(mode="bilinear", align_corners=False)`).
//!
//! `test_simple.py` resizes the sigmoid output and scales it afterwards; here the scaled
//! disparity is resized. Bilinear weights sum to one, so the two orders agree to rounding, and
//! this way the split path's forward pass ([`scaled_disparities`]) serves both.

use std::path::PathBuf;

use burn::tensor::backend::Backend;
use burn::tensor::{Tensor, TensorData};
use rayon::prelude::*;

use crate::predict::{PredictError, check_input_size, load_image, scaled_disparities};
use data::npy::Array;
use model::nets::DepthNet;
use model::resize::resize_bilinear;

/// One scaled-disparity map `[H, W]` per path, in order, at each image's own resolution; an
/// image that cannot be read is an error in its slot and leaves the others alone. `size` is
/// the network's input `(height, width)`; the whole call fails only if the encoder cannot
/// take it.
pub fn predict_pictures<B: Backend>(
    net: &DepthNet<B>,
    device: &B::Device,
    paths: &[PathBuf],
    (height, width): (usize, usize),
    post_process: bool,
) -> Result<Vec<Result<Array, PredictError>>, PredictError> {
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
    let disps = if batch.is_empty() {
        Vec::new()
    } else {
        scaled_disparities(net, device, batch, (height, width), post_process)
    };
    let mut maps = disps.chunks_exact(plane);
    Ok(loaded
        .into_iter()
        .map(|image| {
            let (_, original) = image?;
            let disp = maps.next().expect("one map per readable image");
            Ok(resize_to::<B>(disp, (height, width), original, device))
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
