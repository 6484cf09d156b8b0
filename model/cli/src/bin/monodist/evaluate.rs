//! `monodist evaluate`: predicted disparities, from a file or a trained network, against
//! ground truth.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use clap::{Args, ValueEnum};

use data::gt::DepthMap;
use data::kitti::read_split;
use data::npy::{Array, read_npy};
use eval::make3d::{self, Make3dProtocol};
use eval::{EvalReport, KittiProtocol, Scaling, evaluate_kitti};

use crate::eval_split::{self, Split};
use crate::gt_file;
use crate::inference::{InferenceArgs, predict_split, run_network};

/// The evaluation protocol. The flag's own choice rather than a library enum: Make3D reads
/// other files than the two KITTI protocols ([`KittiProtocol`]).
#[derive(Clone, Copy, PartialEq, Eq, ValueEnum)]
enum ProtocolArg {
    /// Velodyne ground truth, Garg crop, depths in (1e-3, 80).
    Eigen,
    /// KITTI's improved ground truth, every pixel with gt > 0.
    #[value(alias = "eigen_benchmark")]
    EigenBenchmark,
    /// Make3D as Monodepth2 evaluates it (its issue #89): centre crops, depths below 70 m,
    /// four metrics.
    #[value(alias = "make3d")]
    Monodepth2,
    /// Make3D as the SRD authors evaluate it (`evaluate_depth_make3d.py`): whole images and
    /// depth grids, depths 1e-3 to 80 m, KITTI's seven metrics.
    Authors,
}

impl ProtocolArg {
    /// The Make3D protocol this is, if it is one.
    fn make3d(self) -> Option<Make3dProtocol> {
        match self {
            ProtocolArg::Monodepth2 => Some(Make3dProtocol::Monodepth2),
            ProtocolArg::Authors => Some(Make3dProtocol::Authors),
            ProtocolArg::Eigen | ProtocolArg::EigenBenchmark => None,
        }
    }
}

#[derive(Args)]
pub struct EvaluateArgs {
    /// Predicted disparities, an N x H x W float32 `.npy` in split order (Monodepth2's
    /// `--ext_disp_to_eval`; the scaled disparities its `--save_pred_disps` writes).
    #[arg(long, required_unless_present = "weights", conflicts_with = "weights")]
    pred_disps: Option<PathBuf>,
    /// Predict with this checkpoint instead (a folder or weights file, as for `predict`);
    /// needs --split-file (or --eval-split) and --data-path, or Make3D's root.
    #[arg(long)]
    weights: Option<PathBuf>,
    #[command(flatten)]
    inference: InferenceArgs,
    /// The protocol: eigen or eigen-benchmark on KITTI, monodepth2 or authors on Make3D
    /// [default: the --eval-split's (monodepth2 for make3d), else eigen].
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
    /// says otherwise). `make3d`: Make3D's test set at --data-path (or --make3d-root), as
    /// downloaded (Test134/img-*.jpg, Gridlaserdata/depth_sph_corr-*.mat).
    #[arg(long, value_parser = eval_split::parser(), conflicts_with = "split_file")]
    eval_split: Option<Split>,
    /// Monodepth2's splits folder, holding eigen/ and eigen_benchmark/ [default: splits, as
    /// in a Monodepth2 checkout].
    #[arg(long, requires = "eval_split")]
    splits_dir: Option<PathBuf>,
    /// Make3D's test set (the Make3D protocols): Gridlaserdata/, and Test134/ to predict
    /// with --weights; the names come from make3d_test_files.txt where it has one.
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

pub fn run(mut args: EvaluateArgs) -> Result<()> {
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
    Make3d {
        maps: Vec<DepthMap>,
        protocol: Make3dProtocol,
    },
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
            ProtocolArg::Eigen => KittiProtocol::Eigen,
            ProtocolArg::EigenBenchmark => KittiProtocol::EigenBenchmark,
            make3d => {
                let protocol = make3d.make3d().expect("a Make3D protocol");
                let root = args.make3d_root()?;
                if scaling != Scaling::default() {
                    bail!("the Make3D protocols always median-scale; drop the scaling options");
                }
                let maps = make3d::read_ground_truth(root, protocol)?;
                return Ok(GroundTruth::Make3d { maps, protocol });
            }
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
            GroundTruth::Make3d { maps, protocol } => {
                Ok(make3d::evaluate_make3d(maps, pred, *protocol)?)
            }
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

    /// Make3D's test set, for the Make3D protocols.
    fn make3d_root(&self) -> Result<&Path> {
        match &self.make3d_root {
            Some(root) => Ok(root),
            None => bail!(
                "the Make3D protocols need Make3D's test set: --eval-split make3d --data-path \
                 ROOT, or --make3d-root ROOT"
            ),
        }
    }
}

/// Turns --eval-split into the split file, protocol and ground truth it stands for (for
/// Make3D: its root, --data-path), leaving whatever was given explicitly.
fn resolve_eval_split(args: &mut EvaluateArgs) -> Result<()> {
    let split = match args.eval_split {
        None => return Ok(()),
        Some(Split::Make3d) => {
            let protocol = *args.protocol.get_or_insert(ProtocolArg::Monodepth2);
            if protocol.make3d().is_none() {
                bail!("--eval-split make3d is evaluated by --protocol monodepth2 or authors");
            }
            if args.make3d_root.is_none() {
                args.make3d_root = args.inference.data_path.clone();
            }
            println!("-> Evaluating Make3D ({})", args.make3d_root()?.display());
            return Ok(());
        }
        Some(Split::Kitti(split)) => split,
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
    if protocol.make3d().is_some() {
        bail!(
            "--eval-split {} is a KITTI split: its protocols are eigen and eigen-benchmark",
            split.name()
        );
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
            if let Some(protocol) = args.protocol().make3d() {
                return Ok((
                    predict_make3d(weights, args.make3d_root()?, protocol, args)?,
                    weights,
                ));
            }
            let Some(split) = &args.split_file else {
                bail!(
                    "--weights needs --split-file or --eval-split to know which images to predict"
                );
            };
            Ok((
                predict_split(weights, &read_split(split)?, &args.inference)?,
                weights,
            ))
        }
        (None, None) => unreachable!("clap requires --pred-disps or --weights"),
    }
}

/// Every Make3D test image of `root` predicted with `weights`, in list order, each seen as
/// `protocol` shows it to the network.
fn predict_make3d(
    weights: &Path,
    root: &Path,
    protocol: Make3dProtocol,
    args: &EvaluateArgs,
) -> Result<Array> {
    let paths: Vec<PathBuf> = make3d::read_test_names(root)?
        .iter()
        .map(|name| make3d::image_path(root, name))
        .collect();
    let load = |i: usize, size| make3d::load_input(&paths[i], protocol, size);
    run_network(weights, paths.len(), &load, &args.inference)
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
