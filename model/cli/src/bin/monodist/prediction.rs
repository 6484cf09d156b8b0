//! `monodist predict`: disparities of a split's lines as one `.npy`, or depth pictures of
//! any images.

use std::path::PathBuf;

use anyhow::Result;
use clap::{ArgGroup, Args};

use data::kitti::read_split;
use data::npy::write_npy;

use crate::depth_pictures;
use crate::inference::{InferenceArgs, predict_split};

/// Predicts for a split (--split-file) or for pictures (--image-path), never both.
#[derive(Args)]
#[command(group(ArgGroup::new("input").required(true).args(["split_file", "image_path"])))]
pub struct PredictArgs {
    /// A training checkpoint folder (weights.safetensors + config.json, which records the
    /// architecture, input size and depth range), a Monodepth2 model folder (encoder.pth,
    /// depth.pth, pose_encoder.pth, pose.pth) or one weights file (safetensors or .pth, this
    /// project's parameter names or Monodepth2's); the last two take --height, --width,
    /// --min-depth etc.
    #[arg(long)]
    weights: PathBuf,
    /// Split file whose lines to predict, in order, from the KITTI root --data-path.
    #[arg(long)]
    split_file: Option<PathBuf>,
    /// An image (JPEG or PNG, any size) or a folder of them (not its subfolders; files named
    /// *_disp.png or *_offsets.png, this command's own pictures, are skipped). Each gets, at
    /// its own resolution: <stem>_disp.png, the disparity in matplotlib's magma colours
    /// normalised from its minimum to its 95th percentile, and <stem>_disp.npy, the scaled
    /// disparity (float32 H x W), as Monodepth2's test_simple.py. Unreadable images are named
    /// and skipped, and make the command fail after the rest are written.
    #[arg(long, conflicts_with = "data_path")]
    image_path: Option<PathBuf>,
    /// With --split-file: the `.npy` of scaled disparities, N x H x W float32 [default:
    /// pred_disps.npy]. With --image-path: the folder to write into (created) [default: the
    /// images' own folder, as test_simple.py].
    #[arg(long)]
    out: Option<PathBuf>,
    /// With --image-path: also write <stem>_depth.npy, 1 / the scaled disparity (depth in
    /// the network's 0.1 to 100 range; metres only up to scale for a monocular model).
    #[arg(long, conflicts_with = "split_file")]
    save_depth: bool,
    /// With --image-path: also write the decoder's offsets of disparity offset refinement (the
    /// paper's Fig. 4) at full resolution, as the network computes them at its input size:
    /// <stem>_offsets.npy (float32 2 x H x W, x then y, in pixels of the network's output; of
    /// the image itself, not of --post-process's mirror) and <stem>_offsets.png (x above y,
    /// red-blue: 0 pale, the largest magnitude deep red leftwards/upwards and deep blue
    /// rightwards/downwards). A network without offset refinement is refused.
    #[arg(long, conflicts_with = "split_file")]
    save_offsets: bool,
    #[command(flatten)]
    inference: InferenceArgs,
}

pub fn run(args: PredictArgs) -> Result<()> {
    if let Some(image_path) = &args.image_path {
        return depth_pictures::predict_pictures(depth_pictures::PictureJob {
            weights: &args.weights,
            image_path,
            out: args.out.as_deref(),
            save_depth: args.save_depth,
            save_offsets: args.save_offsets,
            inference: &args.inference,
        });
    }
    let split_file = args
        .split_file
        .as_ref()
        .expect("clap requires --split-file or --image-path");
    let out = args.out.unwrap_or_else(|| "pred_disps.npy".into());
    let entries = read_split(split_file)?;
    let pred = predict_split(&args.weights, &entries, &args.inference)?;
    write_npy(&out, &pred)?;
    println!(
        "-> Saved {} disparity maps ({}x{}) to {}",
        pred.shape[0],
        pred.shape[2],
        pred.shape[1],
        out.display()
    );
    Ok(())
}
