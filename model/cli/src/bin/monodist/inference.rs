//! Running a trained depth network: the flags that describe it, loading it, predicting a
//! split with it.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use clap::Args;

use config::{BackendKind, Decoder, Encoder, MonodepthConfig};
use data::kitti::{KittiRaw, SplitEntry};
use data::npy::Array;
use eval::predict::{
    Checkpoint, DepthRange, LoadInput, MAX_DEPTH, MIN_DEPTH, Trained, load_input,
    predict_disparities,
};
use model::backend::{BackendTask, parse_compiled, run_on};

use crate::progress_bar;

/// Running a trained depth network over a split.
#[derive(Args)]
pub struct InferenceArgs {
    /// KITTI raw root holding the split's images (with --split-file).
    #[arg(long)]
    pub data_path: Option<PathBuf>,
    /// Average with the prediction of the mirrored image (Monodepth2's --post_process).
    #[arg(long)]
    pub post_process: bool,
    /// cpu, cuda or wgpu (those compiled into this binary).
    #[arg(long, default_value = "cpu", value_parser = parse_compiled)]
    pub backend: BackendKind,
    /// Device index for GPU backends.
    #[arg(long, default_value_t = 0)]
    pub device: usize,
    /// Images per forward pass (each resized to the network's input size).
    #[arg(long, default_value_t = 16)]
    pub batch_size: usize,
    /// Input height for a bare safetensors file (a checkpoint folder records its own).
    #[arg(long, default_value_t = 192)]
    pub height: usize,
    /// Input width for a bare safetensors file.
    #[arg(long, default_value_t = 640)]
    pub width: usize,
    /// ResNet depth of the encoder, for a bare weights file.
    #[arg(long, default_value_t = 18)]
    pub depth_layers: usize,
    /// The depth encoder, for a bare weights file [default: the ResNet of --depth-layers].
    #[arg(long, value_enum)]
    pub encoder: Option<Encoder>,
    /// The depth decoder, for a bare weights file.
    #[arg(long, value_enum, default_value = "monodepth2")]
    pub decoder: Decoder,
    /// The decoder has disparity offset refinement, for a bare weights file (an HR decoder's
    /// always has: the SRD authors' checkpoints refine).
    #[arg(long)]
    pub offset_refinement: bool,
    /// Depth of the network's largest disparity (its training's --min-depth), for a bare
    /// weights file: a checkpoint folder's config.json records the range it was trained with,
    /// which is used [default: 0.1].
    #[arg(long)]
    pub min_depth: Option<f32>,
    /// Depth of the network's smallest disparity (its training's --max-depth), for a bare
    /// weights file [default: 100].
    #[arg(long)]
    pub max_depth: Option<f32>,
}

/// The checkpoint at `weights`; a bare weights file (or a Monodepth2 model folder) takes its
/// architecture, input size and depth range from the flags. A checkpoint's own depth range is
/// what its disparities mean: --min-depth or --max-depth saying otherwise is refused.
pub fn load_checkpoint(weights: &Path, args: &InferenceArgs) -> Result<Checkpoint> {
    let depth_range = DepthRange::new(
        args.min_depth.unwrap_or(MIN_DEPTH),
        args.max_depth.unwrap_or(MAX_DEPTH),
    )
    .context("--min-depth and --max-depth")?;
    let bare = Trained {
        model: MonodepthConfig {
            depth_layers: args.depth_layers,
            encoder: args.encoder,
            decoder: args.decoder,
            offset_refinement: args.offset_refinement || args.decoder == Decoder::Hr,
            ..MonodepthConfig::default()
        },
        height: args.height,
        width: args.width,
        depth_range,
    };
    let checkpoint = Checkpoint::read(weights, bare)
        .with_context(|| format!("loading {}", weights.display()))?;
    let recorded = checkpoint.trained.depth_range;
    let flagged = args.min_depth.is_some() || args.max_depth.is_some();
    if flagged && recorded != depth_range {
        bail!(
            "{} was trained with depths {} to {}, which its predictions use: drop --min-depth \
             and --max-depth (they are for a bare weights file)",
            weights.display(),
            recorded.min,
            recorded.max
        );
    }
    Ok(checkpoint)
}

/// Loads the checkpoint and predicts every entry of a KITTI split on the chosen backend.
pub fn predict_split(
    weights: &Path,
    entries: &[SplitEntry],
    args: &InferenceArgs,
) -> Result<Array> {
    let Some(data_path) = &args.data_path else {
        bail!("predicting needs --data-path, the KITTI root holding the split's images");
    };
    let raw = KittiRaw::new(data_path);
    let load = |i: usize, (height, width)| load_input(&raw, &entries[i], height, width);
    run_network(weights, entries.len(), &load, args)
}

/// Loads the checkpoint and predicts images `0..count`, as `load` reads them, on the chosen
/// backend.
pub fn run_network(
    weights: &Path,
    count: usize,
    load: &LoadInput,
    args: &InferenceArgs,
) -> Result<Array> {
    let checkpoint = load_checkpoint(weights, args)?;
    let trained = &checkpoint.trained;
    println!(
        "-> Computing predictions with size {}x{}, depths {} to {}, on {}",
        trained.width,
        trained.height,
        trained.depth_range.min,
        trained.depth_range.max,
        args.backend
    );
    struct Predict<'a> {
        checkpoint: Checkpoint,
        count: usize,
        load: &'a LoadInput<'a>,
        args: &'a InferenceArgs,
    }
    impl BackendTask for Predict<'_> {
        type Output = Result<Array>;
        // Inference needs no autodiff: the inner backend runs it.
        fn run<B: burn::tensor::backend::AutodiffBackend>(
            self,
            device: B::Device,
        ) -> Result<Array> {
            let trained = self.checkpoint.trained.clone();
            let net = self.checkpoint.depth_net::<B::InnerBackend>(&device)?;
            let bar = progress_bar(self.count, "predicting");
            let pred = predict_disparities(
                &net,
                &device,
                self.count,
                self.load,
                (trained.height, trained.width),
                trained.depth_range,
                self.args.batch_size,
                self.args.post_process,
                &|n| bar.inc(n as u64),
            )?;
            bar.finish_and_clear();
            Ok(pred)
        }
    }
    let task = Predict {
        checkpoint,
        count,
        load,
        args,
    };
    run_on(args.backend, args.device, task)?
}
