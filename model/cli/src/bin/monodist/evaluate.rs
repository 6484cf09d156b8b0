//! `monodist evaluate`: predicted disparities, from a file or a trained network, against
//! ground truth.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use clap::{Args, ValueEnum};

use data::gt::DepthMap;
use data::kitti::read_split;
use data::npy::{Array, read_npy};
use eval::{EvalReport, KittiProtocol, Scaling, evaluate_kitti, make3d};

use crate::inference::{InferenceArgs, run_network};
use crate::{eval_split, gt_file};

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

#[derive(Args)]
pub struct EvaluateArgs {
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
