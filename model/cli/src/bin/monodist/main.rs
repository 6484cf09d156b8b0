//! `monodist`: synthetic KITTI data, ground-truth export, prediction, evaluation and loader
//! benchmarks.

mod eval_split;
mod gt_file;
mod pictures;

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

use anyhow::{Context, Result, bail};
use clap::{ArgGroup, Args, Parser, Subcommand, ValueEnum};
use indicatif::{ProgressBar, ProgressStyle};

use config::{BackendKind, Decoder, Encoder, MonodepthConfig};
use data::calib::IntrinsicsSource;
use data::gt::{
    DepthMap, GroundTruthSource, VelodyneDepth, export_ground_truth, write_ground_truth,
};
use data::image_io::ImageFormat;
use data::kitti::SplitEntry;
use data::kitti::{KittiRaw, read_split};
use data::loader::{DatasetOptions, EpochLoader, LoaderConfig, TripletDataset};
use data::npy::{Array, read_npy, write_npy};
use data::synth::{SynthConfig, generate};
use eval::predict::{Checkpoint, DepthRange, MAX_DEPTH, MIN_DEPTH, Trained, predict_disparities};
use eval::{EvalReport, KittiProtocol, Scaling, evaluate_kitti, make3d};
use model::backend::{BackendTask, parse_compiled, run_on};

#[derive(Parser)]
#[command(
    name = "monodist",
    version,
    about = "Self-supervised monocular depth (Monodepth2 with self-reference distillation): \
             data, ground truth and evaluation"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Render a procedural dataset in the KITTI raw layout: stereo images, velodyne scans,
    /// dense true depth, calibration and Monodepth2-format split files.
    Synth(SynthArgs),
    /// Export ground-truth depth for a split's lines (Monodepth2's export_gt_depth.py).
    ExportGt(ExportGtArgs),
    /// Evaluate predicted disparities, from a file or a trained network, against ground truth
    /// (Monodepth2's evaluate_depth.py).
    Evaluate(EvaluateArgs),
    /// Predict disparities with a trained depth network: for a split's lines, saved as one
    /// N x H x W `.npy` (Monodepth2's --save_pred_disps), or for any images, as a depth
    /// picture and a `.npy` each (Monodepth2's test_simple.py).
    Predict(PredictArgs),
    /// Measure the training loader's throughput in triplets per second.
    BenchLoader(BenchLoaderArgs),
}

#[derive(Args)]
struct SynthArgs {
    /// Output root (created); gets `<date>/...` and `splits/synth/`.
    #[arg(long)]
    out: PathBuf,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    #[arg(long, default_value_t = 3)]
    drives: u32,
    /// Frames per drive (at least 3).
    #[arg(long, default_value_t = 40)]
    frames: u32,
    #[arg(long, default_value_t = 1242)]
    width: u32,
    #[arg(long, default_value_t = 375)]
    height: u32,
    /// Recording day naming the directories (YYYY_MM_DD).
    #[arg(long, default_value = "2011_09_26")]
    date: String,
    /// Image files: png as KITTI's raw download, jpg (quality 92) as Monodepth2's conversion.
    #[arg(long, value_enum, default_value_t = ImageFormat::Png)]
    image_format: ImageFormat,
    /// Velodyne firings per revolution and laser.
    #[arg(long, default_value_t = 2000)]
    lidar_azimuth_steps: u32,
    #[arg(long, default_value_t = 64)]
    lidar_rings: u32,
    /// Share of each drive's usable frames listed in val_files.txt.
    #[arg(long, default_value_t = 0.1)]
    val_fraction: f64,
    /// Share of each drive's usable frames listed in test_files.txt.
    #[arg(long, default_value_t = 0.2)]
    test_fraction: f64,
}

/// Where ground truth comes from. The flag's own choice rather than a library enum: the
/// velodyne source takes its depth kind from `--velodyne-depth`.
#[derive(Clone, Copy, ValueEnum)]
enum GtSourceArg {
    /// Project velodyne scans (the Eigen split).
    Velodyne,
    /// Read KITTI's improved depth PNGs (the eigen_benchmark split).
    Improved,
}

#[derive(Args)]
struct ExportGtArgs {
    /// KITTI raw root (`<root>/<date>/<drive>/...`).
    #[arg(long)]
    data_path: PathBuf,
    /// Split file (`<date>/<drive> <frame> <l|r>` a line).
    #[arg(long)]
    split_file: PathBuf,
    #[arg(long, value_enum, default_value_t = GtSourceArg::Velodyne)]
    source: GtSourceArg,
    /// Depth stored for velodyne points.
    #[arg(long, value_enum, default_value_t = VelodyneDepth::Forward)]
    velodyne_depth: VelodyneDepth,
    /// Output `.npz`: one H x W float32 array per split line, named 000000, 000001, ...
    #[arg(long, default_value = "gt_depths.npz")]
    out: PathBuf,
}

/// The evaluation protocol. The flag's own choice rather than a library enum: Make3D reads
/// other files than the two KITTI protocols ([`KittiProtocol`]).
#[derive(Clone, Copy, PartialEq, Eq, ValueEnum)]
enum ProtocolArg {
    /// Velodyne ground truth, Garg crop, depths in (1e-3, 80).
    Eigen,
    /// KITTI's improved ground truth, every pixel with gt > 0.
    #[value(alias = "eigen_benchmark")]
    EigenBenchmark,
    /// Make3D (Monodepth2 issue #89): central crop, depths below 70 m.
    Make3d,
}

/// Running a trained depth network over a split.
#[derive(Args)]
struct InferenceArgs {
    /// KITTI raw root holding the split's images (with --split-file).
    #[arg(long)]
    data_path: Option<PathBuf>,
    /// Average with the prediction of the mirrored image (Monodepth2's --post_process).
    #[arg(long)]
    post_process: bool,
    /// cpu, cuda or wgpu (those compiled into this binary).
    #[arg(long, default_value = "cpu", value_parser = parse_compiled)]
    backend: BackendKind,
    /// Device index for GPU backends.
    #[arg(long, default_value_t = 0)]
    device: usize,
    /// Images per forward pass (each resized to the network's input size).
    #[arg(long, default_value_t = 16)]
    batch_size: usize,
    /// Input height for a bare safetensors file (a checkpoint folder records its own).
    #[arg(long, default_value_t = 192)]
    height: usize,
    /// Input width for a bare safetensors file.
    #[arg(long, default_value_t = 640)]
    width: usize,
    /// ResNet depth of the encoder, for a bare weights file.
    #[arg(long, default_value_t = 18)]
    depth_layers: usize,
    /// The depth encoder, for a bare weights file [default: the ResNet of --depth-layers].
    #[arg(long, value_enum)]
    encoder: Option<Encoder>,
    /// The depth decoder, for a bare weights file.
    #[arg(long, value_enum, default_value = "monodepth2")]
    decoder: Decoder,
    /// Monodepth2's decoder has disparity offset refinement, for a bare weights file.
    #[arg(long)]
    offset_refinement: bool,
    /// Depth of the network's largest disparity (its training's --min-depth), for a bare
    /// weights file: a checkpoint folder's config.json records the range it was trained with,
    /// which is used [default: 0.1].
    #[arg(long)]
    min_depth: Option<f32>,
    /// Depth of the network's smallest disparity (its training's --max-depth), for a bare
    /// weights file [default: 100].
    #[arg(long)]
    max_depth: Option<f32>,
}

/// Predicts for a split (--split-file) or for pictures (--image-path), never both.
#[derive(Args)]
#[command(group(ArgGroup::new("input").required(true).args(["split_file", "image_path"])))]
struct PredictArgs {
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

#[derive(Args)]
struct EvaluateArgs {
    /// Predicted disparities, an N x H x W float32 `.npy` in split order (Monodepth2's
    /// `--ext_disp_to_eval`; the scaled disparities its `--save_pred_disps` writes).
    #[arg(long, required_unless_present = "weights", conflicts_with = "weights")]
    pred_disps: Option<PathBuf>,
    /// Predict with this checkpoint instead (a folder or weights file, as for `predict`);
    /// needs --split-file (or --eval-split) and --data-path.
    #[arg(long)]
    weights: Option<PathBuf>,
    #[command(flatten)]
    inference: InferenceArgs,
    /// The protocol [default: the --eval-split's, else eigen].
    #[arg(long, value_enum)]
    protocol: Option<ProtocolArg>,
    /// Ground truth from `export-gt` (KITTI protocols) [default with --eval-split:
    /// SPLITS_DIR/<split>/gt_depths.npz]. Monodepth2's own gt_depths.npz is a pickle, which
    /// is refused: export one with `monodist export-gt`.
    #[arg(long, required_unless_present_any = ["make3d_root", "eval_split"])]
    gt: Option<PathBuf>,
    /// The split the ground truth was exported from: names split lines in errors, and lists
    /// the images to predict with --weights.
    #[arg(long)]
    split_file: Option<PathBuf>,
    /// A KITTI test split by Monodepth2's name, found in its splits folder: the split file is
    /// SPLITS_DIR/<split>/test_files.txt, the protocol the split's own (unless --protocol
    /// says otherwise).
    #[arg(long, value_parser = eval_split::parser(), conflicts_with = "split_file")]
    eval_split: Option<KittiProtocol>,
    /// Monodepth2's splits folder, holding eigen/ and eigen_benchmark/ [default: splits, as
    /// in a Monodepth2 checkout].
    #[arg(long, requires = "eval_split")]
    splits_dir: Option<PathBuf>,
    /// Make3D root holding make3d_test_files.txt and Gridlaserdata/ (Make3D protocol).
    #[arg(long)]
    make3d_root: Option<PathBuf>,
    /// Skip per-image median scaling (stereo-trained models).
    #[arg(long)]
    disable_median_scaling: bool,
    /// Multiply predicted depths by this (5.4 for Monodepth2's stereo models).
    #[arg(long, default_value_t = 1.0)]
    pred_depth_scale_factor: f32,
    /// Also write the metrics as JSON here.
    #[arg(long)]
    out: Option<PathBuf>,
}

#[derive(Args)]
struct BenchLoaderArgs {
    #[arg(long)]
    data_path: PathBuf,
    #[arg(long)]
    split_file: PathBuf,
    #[arg(long, default_value_t = 640)]
    width: usize,
    #[arg(long, default_value_t = 192)]
    height: usize,
    #[arg(long, default_value_t = 12)]
    batch_size: usize,
    /// Batches timed (after the warm-up); the split is reshuffled each epoch when it runs out.
    #[arg(long, default_value_t = 20)]
    batches: usize,
    /// Batches loaded before timing starts: enough to fill the prefetch queue, the pool of
    /// recycled batch buffers (prefetch + 2) and the page cache.
    #[arg(long, default_value_t = 6)]
    warmup: usize,
    #[arg(long, default_value_t = 4)]
    prefetch: usize,
    /// Turn off flips and colour jitter.
    #[arg(long)]
    no_augment: bool,
    /// Do not draw the auto-mask's tie-break noise with each sample.
    #[arg(long)]
    no_tie_break_noise: bool,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    #[arg(long, value_enum, default_value_t = IntrinsicsSource::Monodepth2)]
    intrinsics: IntrinsicsSource,
    /// Skip split lines whose frames are missing (and report how many).
    #[arg(long)]
    skip_missing: bool,
    /// Skip samples with unreadable images or calibration (and report how many).
    #[arg(long)]
    skip_bad: bool,
}

fn main() -> Result<()> {
    match Cli::parse().command {
        Command::Synth(args) => synth(args),
        Command::ExportGt(args) => export_gt(args),
        Command::Evaluate(args) => evaluate(args),
        Command::Predict(args) => predict(args),
        Command::BenchLoader(args) => bench_loader(args),
    }
}

fn progress_bar(len: usize, what: &str) -> ProgressBar {
    let bar = ProgressBar::new(len as u64);
    bar.set_style(
        ProgressStyle::with_template(&format!(
            "{{spinner}} {what} {{bar:40}} {{pos}}/{{len}} [{{elapsed_precise}} < {{eta}}]"
        ))
        .expect("valid progress template"),
    );
    bar
}

fn synth(args: SynthArgs) -> Result<()> {
    let config = SynthConfig {
        seed: args.seed,
        drives: args.drives,
        frames: args.frames,
        width: args.width,
        height: args.height,
        date: args.date,
        image_format: args.image_format,
        lidar: data::synth::LidarModel {
            rings: args.lidar_rings,
            azimuth_steps: args.lidar_azimuth_steps,
            ..Default::default()
        },
        val_fraction: args.val_fraction,
        test_fraction: args.test_fraction,
    };
    let bar = progress_bar((config.drives * config.frames) as usize, "rendering frames");
    let summary = generate(&args.out, &config, &|| bar.inc(1))
        .with_context(|| format!("generating a synthetic dataset in {}", args.out.display()))?;
    bar.finish_and_clear();
    println!(
        "-> Wrote {} frames to {}; splits in {}: {} train, {} val, {} test",
        summary.frames_written,
        args.out.display(),
        summary.split_dir.display(),
        summary.train,
        summary.val,
        summary.test
    );
    Ok(())
}

fn export_gt(args: ExportGtArgs) -> Result<()> {
    let entries = read_split(&args.split_file)?;
    let source = match args.source {
        GtSourceArg::Velodyne => GroundTruthSource::Velodyne(args.velodyne_depth),
        GtSourceArg::Improved => GroundTruthSource::Improved,
    };
    println!(
        "-> Exporting ground truth depths for {}",
        args.split_file.display()
    );
    let bar = progress_bar(entries.len(), "ground truth");
    let depths = export_ground_truth(&KittiRaw::new(&args.data_path), &entries, source, &|| {
        bar.inc(1)
    })?;
    bar.finish_and_clear();
    write_ground_truth(&args.out, &depths)?;
    println!(
        "-> Saved {} depth maps to {}",
        depths.len(),
        args.out.display()
    );
    Ok(())
}

fn evaluate(mut args: EvaluateArgs) -> Result<()> {
    resolve_eval_split(&mut args)?;
    let scaling = Scaling {
        median: !args.disable_median_scaling,
        factor: args.pred_depth_scale_factor,
    };
    // The ground truth first: a file that cannot be used must not wait for every prediction.
    let truth = GroundTruth::read(&args, scaling)?;
    let (pred, source) = predictions(&args)?;
    println!("-> Evaluating");
    let report = truth.evaluate(&pred, source, scaling)?;
    print_report(&report);
    if let Some(out) = &args.out {
        write_json(out, &report)?;
    }
    Ok(())
}

/// The ground truth of the chosen protocol, read and checked against the split.
enum GroundTruth {
    Make3d(Vec<DepthMap>),
    Kitti {
        maps: Vec<DepthMap>,
        /// The --split-file line of each map, for errors.
        lines: Vec<usize>,
        path: PathBuf,
        protocol: KittiProtocol,
    },
}

impl GroundTruth {
    fn read(args: &EvaluateArgs, scaling: Scaling) -> Result<Self> {
        let protocol = match args.protocol() {
            ProtocolArg::Make3d => {
                let Some(root) = &args.make3d_root else {
                    bail!("--protocol make3d needs --make3d-root");
                };
                if scaling != Scaling::default() {
                    bail!("the Make3D protocol always median-scales; drop the scaling options");
                }
                return Ok(GroundTruth::Make3d(make3d::read_ground_truth(root)?));
            }
            ProtocolArg::Eigen => KittiProtocol::Eigen,
            ProtocolArg::EigenBenchmark => KittiProtocol::EigenBenchmark,
        };
        let Some(path) = &args.gt else {
            bail!("the KITTI protocols need --gt (from `monodist export-gt`)");
        };
        let maps = gt_file::read_gt(path, args.split_file.as_deref())?;
        let lines: Vec<usize> = match &args.split_file {
            Some(split) => {
                let entries = read_split(split)?;
                if entries.len() != maps.len() {
                    bail!(
                        "{} lists {} images but {} holds {} ground-truth maps",
                        split.display(),
                        entries.len(),
                        path.display(),
                        maps.len()
                    );
                }
                entries.iter().map(|e| e.line).collect()
            }
            None => (1..=maps.len()).collect(),
        };
        Ok(GroundTruth::Kitti {
            maps,
            lines,
            path: path.clone(),
            protocol,
        })
    }

    /// The report of `pred` (from `source`) against this ground truth.
    fn evaluate(&self, pred: &Array, source: &Path, scaling: Scaling) -> Result<EvalReport> {
        match self {
            GroundTruth::Make3d(maps) => Ok(make3d::evaluate_make3d(maps, pred)?),
            GroundTruth::Kitti {
                maps,
                lines,
                path,
                protocol,
            } => {
                if scaling.median {
                    println!("   Mono evaluation - using median scaling");
                }
                evaluate_kitti(maps, pred, lines, *protocol, scaling).with_context(|| {
                    format!("evaluating {} against {}", source.display(), path.display())
                })
            }
        }
    }
}

impl EvaluateArgs {
    fn protocol(&self) -> ProtocolArg {
        self.protocol.unwrap_or(ProtocolArg::Eigen)
    }
}

/// Turns --eval-split into the split file, protocol and ground truth it stands for, leaving
/// whatever was given explicitly.
fn resolve_eval_split(args: &mut EvaluateArgs) -> Result<()> {
    let Some(split) = args.eval_split else {
        return Ok(());
    };
    let dir = args
        .splits_dir
        .clone()
        .unwrap_or_else(|| eval_split::DEFAULT_SPLITS_DIR.into());
    let files = eval_split::resolve(&dir, split)?;
    let protocol = args.protocol.get_or_insert(match split {
        KittiProtocol::Eigen => ProtocolArg::Eigen,
        KittiProtocol::EigenBenchmark => ProtocolArg::EigenBenchmark,
    });
    if *protocol == ProtocolArg::Make3d {
        bail!("--eval-split names a KITTI split; the Make3D protocol reads --make3d-root");
    }
    println!(
        "-> Evaluating the {} split ({})",
        split.name(),
        files.split_file.display()
    );
    args.split_file = Some(files.split_file);
    args.gt.get_or_insert(files.gt);
    Ok(())
}

/// The disparities to evaluate, from --pred-disps or predicted with --weights, and where they
/// came from.
fn predictions(args: &EvaluateArgs) -> Result<(Array, &Path)> {
    match (&args.pred_disps, &args.weights) {
        (Some(path), _) => {
            println!("-> Loading predictions from {}", path.display());
            Ok((read_npy(path)?, path))
        }
        (None, Some(weights)) => {
            if args.protocol() == ProtocolArg::Make3d {
                bail!("--weights evaluates KITTI splits; for Make3D pass --pred-disps");
            }
            let Some(split) = &args.split_file else {
                bail!(
                    "--weights needs --split-file or --eval-split to know which images to predict"
                );
            };
            Ok((
                run_network(weights, &read_split(split)?, &args.inference)?,
                weights,
            ))
        }
        (None, None) => unreachable!("clap requires --pred-disps or --weights"),
    }
}

fn predict(args: PredictArgs) -> Result<()> {
    if let Some(image_path) = &args.image_path {
        return pictures::predict_pictures(pictures::PictureJob {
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
    let pred = run_network(&args.weights, &entries, &args.inference)?;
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

/// The checkpoint at `weights`; a bare weights file (or a Monodepth2 model folder) takes its
/// architecture, input size and depth range from the flags. A checkpoint's own depth range is
/// what its disparities mean: --min-depth or --max-depth saying otherwise is refused.
fn load_checkpoint(weights: &Path, args: &InferenceArgs) -> Result<Checkpoint> {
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
            offset_refinement: args.offset_refinement,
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

/// Loads the checkpoint and predicts every entry on the chosen backend.
fn run_network(weights: &Path, entries: &[SplitEntry], args: &InferenceArgs) -> Result<Array> {
    let Some(data_path) = &args.data_path else {
        bail!("predicting needs --data-path, the KITTI root holding the split's images");
    };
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
        raw: KittiRaw,
        entries: &'a [SplitEntry],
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
            let bar = progress_bar(self.entries.len(), "predicting");
            let pred = predict_disparities(
                &net,
                &device,
                &self.raw,
                self.entries,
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
        raw: KittiRaw::new(data_path),
        entries,
        args,
    };
    run_on(args.backend, args.device, task)?
}

fn print_report(report: &EvalReport) {
    print!("{}", report.table());
    println!("\n-> Done!");
}

fn write_json(path: &Path, report: &EvalReport) -> Result<()> {
    let text = serde_json::to_string_pretty(&report.to_json())?;
    std::fs::write(path, text + "\n").with_context(|| format!("writing {}", path.display()))?;
    println!("-> Wrote {}", path.display());
    Ok(())
}

fn bench_loader(args: BenchLoaderArgs) -> Result<()> {
    let options = DatasetOptions {
        skip_missing: args.skip_missing,
        skip_bad: args.skip_bad,
        intrinsics: args.intrinsics,
    };
    let dataset = Arc::new(TripletDataset::open(
        &args.data_path,
        &args.split_file,
        options,
    )?);
    if dataset.skipped_missing + dataset.skipped_bad_calib > 0 {
        println!(
            "-> Skipped {} lines with missing frames and {} with bad calibration",
            dataset.skipped_missing, dataset.skipped_bad_calib
        );
    }
    let config = LoaderConfig {
        height: args.height,
        width: args.width,
        batch_size: args.batch_size,
        augment: !args.no_augment,
        tie_break_draws: usize::from(!args.no_tie_break_noise),
        seed: args.seed,
        prefetch: args.prefetch,
        skip_bad: args.skip_bad,
        ..LoaderConfig::default()
    };
    config.validate()?;
    if dataset.len() < config.batch_size {
        bail!(
            "{} has {} triplets, fewer than one batch",
            args.split_file.display(),
            dataset.len()
        );
    }
    println!(
        "-> {} triplets, {}x{}, batch {}, {} rayon threads",
        dataset.len(),
        args.width,
        args.height,
        args.batch_size,
        rayon::current_num_threads()
    );
    let (timed_triplets, seconds, skipped) = time_batches(&dataset, &config, &args)?;
    if skipped > 0 {
        println!("-> Skipped {skipped} bad samples");
    }
    println!(
        "-> {timed_triplets} triplets in {seconds:.2} s: {:.1} triplets/s at {}x{}",
        timed_triplets as f64 / seconds,
        args.width,
        args.height
    );
    Ok(())
}

/// Loads --warmup then --batches batches, starting a new epoch when one runs out: the
/// triplets timed, the seconds they took and the bad samples skipped.
fn time_batches(
    dataset: &Arc<TripletDataset>,
    config: &LoaderConfig,
    args: &BenchLoaderArgs,
) -> Result<(usize, f64, usize)> {
    let bar = progress_bar(args.warmup + args.batches, "batches");
    let mut epoch = 0;
    let mut loader = EpochLoader::new(Arc::clone(dataset), config.clone(), epoch)?;
    let mut timed_triplets = 0;
    let mut skipped = 0;
    let mut start = Instant::now();
    for i in 0..args.warmup + args.batches {
        if i == args.warmup {
            start = Instant::now();
        }
        let batch = match loader.next() {
            Some(batch) => batch?,
            None => {
                skipped += loader.skipped_bad();
                epoch += 1;
                loader = EpochLoader::new(Arc::clone(dataset), config.clone(), epoch)?;
                loader.next().context("an epoch with no batches")??
            }
        };
        if i >= args.warmup {
            timed_triplets += batch.len();
        }
        loader.recycle(batch);
        bar.inc(1);
    }
    let seconds = start.elapsed().as_secs_f64();
    bar.finish_and_clear();
    Ok((timed_triplets, seconds, skipped + loader.skipped_bad()))
}
