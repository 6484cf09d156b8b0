//! Command-line interface.

use std::net::SocketAddr;
use std::num::{IntErrorKind, NonZeroU64, NonZeroUsize, ParseIntError};
use std::path::{Path, PathBuf};
use std::str::FromStr;

use anyhow::{Context, Result, anyhow, bail};
use clap::builder::{PossibleValuesParser, TypedValueParser};
use clap::{ArgGroup, Parser};
use model::backend::BackendKind;
use model::config::{MaskKind, MvcSources, TrainConfig};
use model::nets::{ArchitectureError, Decoder, Encoder};
use model::precision::Precision;

use crate::presets::{Method, MvcPose, Optimizer, Preset, Scheduler, Switch};

/// Coordinates a data-parallel monodist training run.
///
/// Workers (`worker --coordinator URL`) register, get a rank, the configuration and the
/// initial weights, train on their share of every epoch and all-reduce gradients among
/// themselves. The coordinator checks at every epoch end that the replicas agree bit for bit,
/// writes the checkpoint, hands out the teacher and records metrics.
///
/// Quick start, everything on this machine (a synthetic dataset, tiny model input):
///
///     coordinator --spawn-local
#[derive(Debug, Parser)]
#[command(version, max_term_width = 100)]
// What a checkpoint records and --resume continues: giving any of it with --resume is an error.
#[command(group(ArgGroup::new("configuration").multiple(true)))]
pub struct Args {
    /// Number of workers to wait for (default: the preset's; 1 without one, 2 in the demo).
    #[arg(long, help_heading = "Run")]
    pub workers: Option<usize>,
    /// Address to serve the Coordinator service on.
    #[arg(long, default_value = "0.0.0.0:50051", help_heading = "Run")]
    pub listen: SocketAddr,
    /// Run folder: checkpoints, metrics.jsonl, worker logs.
    #[arg(long, default_value = "monodist-out", help_heading = "Run")]
    pub out: PathBuf,
    /// Continue from the newest checkpoint in --out whose files match their digests (newer
    /// ones that do not are skipped, with the reason); the configuration comes from it (only
    /// --epochs, --steps, --workers and --teacher-precision may change).
    #[arg(long, conflicts_with = "configuration", help_heading = "Run")]
    pub resume: bool,
    /// The run's configuration from a file: TOML as --print-config writes it, or a
    /// checkpoint's config.json to repeat its run; flags given beside it override it.
    #[arg(long, conflicts_with_all = ["preset", "method", "resume"], help_heading = "Run")]
    pub config: Option<PathBuf>,
    /// Print the configuration these flags make, as TOML for --config, and exit.
    #[arg(long, conflicts_with = "resume", help_heading = "Run")]
    pub print_config: bool,
    /// Seconds to wait for all workers to register.
    #[arg(
        long,
        default_value_t = 600,
        value_parser = count::<NonZeroU64>.map(NonZeroU64::get),
        help_heading = "Run"
    )]
    pub register_timeout: u64,
    /// Seconds without a heartbeat after which a worker counts as lost and the run stops; a
    /// worker whose training step does not move for 20 times this counts as stalled.
    #[arg(
        long,
        default_value_t = 60,
        value_parser = count::<NonZeroU64>.map(NonZeroU64::get),
        help_heading = "Run"
    )]
    pub heartbeat_timeout: u64,
    /// Keep only the K newest checkpoints: older ones are removed after each write (never the
    /// one just written) [default: keep all].
    #[arg(long, value_name = "K", value_parser = count::<NonZeroUsize>, help_heading = "Run")]
    pub keep_last: Option<NonZeroUsize>,
    /// Folder for TensorBoard event files: `tensorboard --logdir DIR` shows the losses, the
    /// learning rate, throughput and time shares per step [default: OUT/tensorboard].
    #[arg(long, conflicts_with = "no_tensorboard", help_heading = "Run")]
    pub tensorboard: Option<PathBuf>,
    /// Write no TensorBoard event files.
    #[arg(long, help_heading = "Run")]
    pub no_tensorboard: bool,

    /// File holding the run's shared secret (else $MONODIST_TOKEN; --spawn-local makes one).
    #[arg(long, help_heading = "Security")]
    pub token_file: Option<PathBuf>,
    /// PEM certificate of this server (TLS needs --tls-cert, --tls-key and --tls-ca).
    #[arg(long, help_heading = "Security")]
    pub tls_cert: Option<PathBuf>,
    /// PEM private key of --tls-cert.
    #[arg(long, help_heading = "Security")]
    pub tls_key: Option<PathBuf>,
    /// PEM CA certificate that signed every certificate of the run (passed to local workers).
    #[arg(long, help_heading = "Security")]
    pub tls_ca: Option<PathBuf>,
    /// Mutual TLS: serve only callers whose certificate (a worker's --tls-cert) this PEM CA
    /// signed; others fail the handshake [default: any caller that completes TLS, the token
    /// still gating every call]. Passed to local workers, whose Peer service then requires
    /// the same of the other workers.
    #[arg(long, help_heading = "Security")]
    pub tls_client_ca: Option<PathBuf>,

    /// Start the workers on this machine (the `worker` binary next to this one).
    #[arg(long, help_heading = "Local workers")]
    pub spawn_local: bool,
    /// Backend of the local workers (which of them a worker has, it checks itself).
    #[arg(long, default_value = "cpu", value_parser = backends(), help_heading = "Local workers")]
    pub backend: String,
    /// Devices of the local workers, one worker each, in rank order: `--gpus 0,1,2,3` puts
    /// rank r on device r; a device may repeat (`0,0`: two workers share GPU 0). Sets
    /// --workers [default: every worker on device 0].
    #[arg(
        long,
        value_delimiter = ',',
        requires = "spawn_local",
        help_heading = "Local workers"
    )]
    pub gpus: Vec<usize>,
    /// The worker binary (default: `worker` next to this executable).
    #[arg(long, help_heading = "Local workers")]
    pub worker_bin: Option<PathBuf>,

    /// Starting point for the sizes below; with --spawn-local and no --data: demo.
    #[arg(long, group = "configuration", value_enum, help_heading = "Training")]
    pub preset: Option<Preset>,
    /// Baseline Monodepth2, or the paper's method.
    #[arg(long, value_enum, default_value = "paper", help_heading = "Training")]
    pub method: Method,
    /// KITTI raw root, or a dataset made by `monodist synth` (with --spawn-local and no
    /// --data: a synthetic dataset made once in the cache folder).
    #[arg(long, group = "configuration", help_heading = "Training")]
    pub data: Option<PathBuf>,
    /// Training split: a file, or NAME for DATA/splits/NAME/train_files.txt.
    #[arg(long, group = "configuration", help_heading = "Training")]
    pub split: Option<String>,
    #[arg(long, group = "configuration", help_heading = "Training")]
    pub height: Option<usize>,
    #[arg(long, group = "configuration", help_heading = "Training")]
    pub width: Option<usize>,
    /// The depth network's encoder; the pose network stays Monodepth2's ResNet18 [default:
    /// resnet18].
    #[arg(long, group = "configuration", value_enum, help_heading = "Training")]
    pub encoder: Option<Encoder>,
    /// The depth network's decoder: `hr` (HR-Depth's, with offset refinement, as the SRD
    /// authors train) or `monodepth2` [default: --method paper's hr, baseline's monodepth2].
    #[arg(long, group = "configuration", value_enum, help_heading = "Training")]
    pub decoder: Option<Decoder>,
    /// Samples per worker per micro-batch.
    #[arg(long, group = "configuration", help_heading = "Training")]
    pub batch_size: Option<usize>,
    /// Micro-batches each worker accumulates per optimiser step.
    #[arg(long, group = "configuration", help_heading = "Training")]
    pub grad_accum: Option<usize>,
    #[arg(long, help_heading = "Training")]
    pub epochs: Option<usize>,
    /// Cap on optimiser steps per epoch.
    #[arg(long, help_heading = "Training")]
    pub steps: Option<usize>,
    #[arg(long, group = "configuration", help_heading = "Training")]
    pub seed: Option<u64>,
    /// Base learning rate of the optimizer, above 0 [default: 1e-4].
    #[arg(
        long,
        group = "configuration",
        value_parser = positive_finite,
        allow_negative_numbers = true,
        help_heading = "Training"
    )]
    pub lr: Option<f64>,
    /// `adam` (Monodepth2: no weight decay) or `adamw` (the paper: weight decay 1e-2)
    /// [default: adamw].
    #[arg(long, group = "configuration", value_enum, help_heading = "Training")]
    pub optimizer: Option<Optimizer>,
    /// How the learning rate decays [default: exponential].
    #[arg(long, group = "configuration", value_enum, help_heading = "Training")]
    pub scheduler: Option<Scheduler>,
    /// Epochs at the full rate before `--scheduler step` lowers it tenfold [default: 15].
    #[arg(
        long,
        group = "configuration",
        requires = "scheduler",
        help_heading = "Training"
    )]
    pub scheduler_step_size: Option<usize>,
    /// Torchvision's ImageNet ResNet weights for both encoders (the pose encoder alone with a
    /// transformer --encoder): the `.pth` torchvision
    /// downloads (e.g. resnet18-f37072fd.pth from download.pytorch.org/models/), or safetensors.
    #[arg(long, group = "configuration", help_heading = "Training")]
    pub imagenet_weights: Option<PathBuf>,
    /// No flips or colour jitter.
    #[arg(long, group = "configuration", help_heading = "Training")]
    pub no_augment: bool,
    /// No 1e-5 noise on the auto-mask's identity terms.
    #[arg(long, group = "configuration", help_heading = "Training")]
    pub no_tie_break_noise: bool,
    /// Skip split lines whose frames are missing.
    #[arg(long, group = "configuration", help_heading = "Training")]
    pub skip_missing: bool,
    /// Skip samples whose images cannot be decoded.
    #[arg(long, group = "configuration", help_heading = "Training")]
    pub skip_bad: bool,

    /// Number format of the frozen teacher's forward passes: f16 moves half the bytes of the
    /// method's costliest part on a GPU (on the CPU backend it is slower); depths, poses and
    /// the multiview check stay f32 [default: f32].
    #[arg(long, value_enum, help_heading = "Training")]
    pub teacher_precision: Option<Precision>,

    /// Self-reference distillation from the previous epoch's snapshot (default: --method's).
    #[arg(
        long,
        group = "configuration",
        value_enum,
        help_heading = "Method (ablations)"
    )]
    pub distillation: Option<Switch>,
    /// Disparity offset refinement in the depth decoder (default: --method's).
    #[arg(
        long,
        group = "configuration",
        value_enum,
        help_heading = "Method (ablations)"
    )]
    pub offset_refinement: Option<Switch>,
    /// Which teacher pixels the distillation trusts [default: hard].
    #[arg(
        long,
        group = "configuration",
        value_enum,
        help_heading = "Method (ablations)"
    )]
    pub mask: Option<MaskKind>,
    /// Source frames of the multiview check [default: both].
    #[arg(
        long,
        group = "configuration",
        value_enum,
        help_heading = "Method (ablations)"
    )]
    pub mvc_sources: Option<MvcSources>,
    /// Pose of the multiview check [default: teacher].
    #[arg(
        long,
        group = "configuration",
        value_enum,
        help_heading = "Method (ablations)"
    )]
    pub mvc_pose: Option<MvcPose>,
    /// Hard mask: keep pixels whose reprojection error is below alpha x its image mean [default: 4].
    #[arg(
        long,
        group = "configuration",
        value_parser = non_negative_finite,
        allow_negative_numbers = true,
        help_heading = "Method (ablations)"
    )]
    pub alpha: Option<f64>,
    /// Hard mask: keep pixels whose geometric error is below beta x its image mean [default: 4].
    #[arg(
        long,
        group = "configuration",
        value_parser = non_negative_finite,
        allow_negative_numbers = true,
        help_heading = "Method (ablations)"
    )]
    pub beta: Option<f64>,
    /// Weight of the distillation loss from the second epoch on [default: 0.1].
    #[arg(
        long,
        group = "configuration",
        value_parser = non_negative_finite,
        allow_negative_numbers = true,
        help_heading = "Method (ablations)"
    )]
    pub gamma: Option<f64>,
}

impl Args {
    /// The configuration of a fresh run: method, then preset, then explicit flags.
    /// `data` is --data or the demo dataset.
    pub fn train_config(&self, data: &Path, demo: bool) -> Result<TrainConfig> {
        let split = match (&self.split, demo) {
            (Some(split), _) => resolve_split(data, split)?,
            (None, true) => resolve_split(data, "synth")?,
            (None, false) => bail!("--split is required with --data (e.g. --split eigen_zhou)"),
        };
        let mut config = self.method.config(data.to_path_buf(), split);
        let preset = self.preset.or(demo.then_some(Preset::Demo));
        if let Some(preset) = preset {
            preset.apply(&mut config);
        }
        self.with_flags(config)
    }

    /// A fresh run's configuration from --config FILE, with the flags given beside it.
    pub fn file_config(&self, file: &Path) -> Result<TrainConfig> {
        let mut config = crate::config_file::read(file)?;
        if let Some(data) = &self.data {
            config.data = data.clone();
        }
        if let Some(split) = &self.split {
            config.split = resolve_split(&config.data, split)?;
        }
        self.with_flags(config)
    }

    /// `config` with every flag given applied over it, checked.
    fn with_flags(&self, mut config: TrainConfig) -> Result<TrainConfig> {
        set(&mut config.height, self.height);
        set(&mut config.width, self.width);
        set(&mut config.model.encoder, self.encoder.map(Some));
        set(&mut config.model.decoder, self.decoder);
        set(&mut config.batch_size, self.batch_size);
        set(&mut config.grad_accum, self.grad_accum);
        set(&mut config.seed, self.seed);
        set(&mut config.optimizer.lr, self.lr);
        self.apply_optimizer(&mut config)?;
        set(
            &mut config.imagenet_weights,
            self.imagenet_weights.clone().map(Some),
        );
        // Switches only turn their setting one way, so a file's setting stands without them.
        config.augment &= !self.no_augment;
        config.tie_break_noise &= !self.no_tie_break_noise;
        config.skip_missing |= self.skip_missing;
        config.skip_bad |= self.skip_bad;
        self.apply_method_switches(&mut config);
        self.apply_run_shape(&mut config);
        validate(&config)?;
        self.check_gpus(&config)?;
        Ok(config)
    }

    /// On --resume: the checkpoint's configuration, with the run's shape as given (clap has
    /// refused every flag that would change the rest).
    pub fn resume_config(&self, mut config: TrainConfig) -> Result<TrainConfig> {
        self.apply_run_shape(&mut config);
        validate(&config)?;
        self.check_gpus(&config)?;
        Ok(config)
    }

    /// --gpus names one device per worker.
    fn check_gpus(&self, config: &TrainConfig) -> Result<()> {
        if !self.gpus.is_empty() && self.gpus.len() != config.workers {
            bail!(
                "--gpus lists {} devices for {} workers: give one device per worker",
                self.gpus.len(),
                config.workers
            );
        }
        Ok(())
    }

    /// Where the TensorBoard event files go, unless --no-tensorboard.
    pub fn tensorboard_dir(&self) -> Option<PathBuf> {
        if self.no_tensorboard {
            return None;
        }
        Some(
            self.tensorboard
                .clone()
                .unwrap_or_else(|| self.out.join("tensorboard")),
        )
    }

    fn apply_optimizer(&self, config: &mut TrainConfig) -> Result<()> {
        if let Some(optimizer) = self.optimizer {
            optimizer.apply(&mut config.optimizer);
        }
        if self.scheduler_step_size.is_some() && self.scheduler != Some(Scheduler::Step) {
            bail!("--scheduler-step-size applies to --scheduler step");
        }
        if let Some(scheduler) = self.scheduler {
            let step_size = self
                .scheduler_step_size
                .unwrap_or(Scheduler::DEFAULT_STEP_SIZE);
            config.optimizer.schedule = scheduler.schedule(step_size);
        }
        Ok(())
    }

    fn apply_method_switches(&self, config: &mut TrainConfig) {
        let method = &mut config.method;
        set(&mut method.distillation, self.distillation.map(Switch::on));
        set(
            &mut config.model.offset_refinement,
            self.offset_refinement.map(Switch::on),
        );
        set(&mut method.mask, self.mask);
        set(&mut method.sources, self.mvc_sources);
        set(
            &mut method.teacher_pose,
            self.mvc_pose.map(|pose| pose == MvcPose::Teacher),
        );
        set(&mut method.alpha, self.alpha);
        set(&mut method.beta, self.beta);
        set(&mut method.gamma, self.gamma);
    }

    /// What may differ between a run and its resumption: how long, how wide, how fast.
    fn apply_run_shape(&self, config: &mut TrainConfig) {
        let one_per_gpu = (!self.gpus.is_empty()).then_some(self.gpus.len());
        set(&mut config.workers, self.workers.or(one_per_gpu));
        set(
            &mut config.method.teacher_precision,
            self.teacher_precision.map(Some),
        );
        set(&mut config.epochs, self.epochs);
        if self.steps.is_some() {
            config.steps_per_epoch = self.steps;
        }
    }
}

fn set<T>(field: &mut T, value: Option<T>) {
    if let Some(v) = value {
        *field = v;
    }
}

/// A split file, or a split name under `data/splits/`.
fn resolve_split(data: &Path, split: &str) -> Result<PathBuf> {
    let as_file = PathBuf::from(split);
    if as_file.is_file() {
        return Ok(as_file);
    }
    let named = data.join("splits").join(split).join("train_files.txt");
    if named.is_file() {
        return Ok(named);
    }
    bail!("split `{split}` is neither a file nor {}", named.display())
}

/// clap's parser of a count that must be at least 1 (`T` a `NonZero` integer).
fn count<T: FromStr<Err = ParseIntError>>(s: &str) -> Result<T, String> {
    s.parse().map_err(|e: ParseIntError| match e.kind() {
        IntErrorKind::Zero => "must be at least 1".to_string(),
        _ => e.to_string(),
    })
}

/// clap's parser of a finite number above 0.
fn positive_finite(s: &str) -> Result<f64, String> {
    let value = finite(s)?;
    if value > 0.0 {
        return Ok(value);
    }
    Err(format!("must be above 0 (got {s})"))
}

/// clap's parser of a finite number of at least 0.
fn non_negative_finite(s: &str) -> Result<f64, String> {
    let value = finite(s)?;
    if value >= 0.0 {
        return Ok(value);
    }
    Err(format!("must be at least 0 (got {s})"))
}

fn finite(s: &str) -> Result<f64, String> {
    let value: f64 = s.parse().map_err(|e| format!("{e} (got {s})"))?;
    if value.is_finite() {
        return Ok(value);
    }
    Err(format!("must be a finite number (got {s})"))
}

/// Every backend a worker can be built with: which of them it has, only the worker knows.
fn backends() -> PossibleValuesParser {
    let kinds = [BackendKind::Cpu, BackendKind::Cuda, BackendKind::Wgpu];
    PossibleValuesParser::new(kinds.map(BackendKind::name))
}

/// The configuration as a whole: flags are checked as clap reads them, but presets and, on
/// --resume, a checkpoint's config.json reach here without clap.
fn validate(config: &TrainConfig) -> Result<()> {
    let positive = [
        ("--workers", config.workers),
        ("--batch-size", config.batch_size),
        ("--grad-accum", config.grad_accum),
        ("--epochs", config.epochs),
        ("--steps", config.steps_per_epoch.unwrap_or(1)),
    ];
    for (name, value) in positive {
        if value == 0 {
            bail!("{name} must be at least 1");
        }
    }
    let lr = config.optimizer.lr;
    if !(lr.is_finite() && lr > 0.0) {
        bail!("--lr must be a finite number above 0 (got {lr})");
    }
    let method = &config.method;
    let weights = [
        ("--alpha", method.alpha),
        ("--beta", method.beta),
        ("--gamma", method.gamma),
    ];
    for (name, value) in weights {
        if !(value.is_finite() && value >= 0.0) {
            bail!("{name} must be a finite number of at least 0 (got {value})");
        }
    }
    config
        .model
        .check(config.height, config.width)
        .map_err(|err| match err {
            ArchitectureError::Size { .. } => anyhow!("--height and --width: {err}"),
            other => anyhow!(other),
        })?;
    if let Some(path) = &config.imagenet_weights {
        std::fs::metadata(path)
            .with_context(|| format!("--imagenet-weights {}", path.display()))?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn parse(args: &[&str]) -> Args {
        Args::try_parse_from(std::iter::once("coordinator").chain(args.iter().copied())).unwrap()
    }

    /// Why a fresh run's configuration from `args` on `data` is refused.
    fn config_error(data: &Path, args: &[&str]) -> String {
        parse(args)
            .train_config(data, false)
            .unwrap_err()
            .to_string()
    }

    /// A folder holding an empty split file, and that file's path.
    fn split_file() -> (tempfile::TempDir, String) {
        let dir = tempfile::tempdir().unwrap();
        let split = dir.path().join("train.txt");
        std::fs::write(&split, "").unwrap();
        let split = split.to_str().unwrap().to_string();
        (dir, split)
    }

    #[test]
    fn flags_override_the_preset() {
        let (dir, split) = split_file();
        let args = parse(&[
            "--preset",
            "paper-1024x320-4gpu",
            "--split",
            &split,
            "--batch-size",
            "2",
            "--grad-accum",
            "3",
            "--method",
            "baseline",
        ]);
        let config = args.train_config(dir.path(), false).unwrap();
        assert_eq!(
            (config.width, config.height, config.workers),
            (1024, 320, 4)
        );
        assert_eq!((config.batch_size, config.grad_accum), (2, 3));
        assert!(!config.method.distillation);
        assert_eq!(config.split, PathBuf::from(&split));
    }

    #[test]
    fn ablation_switches_override_the_method() {
        let (dir, split) = split_file();
        let split = split.as_str();
        let config = parse(&[
            "--split",
            split,
            "--offset-refinement",
            "off",
            "--mask",
            "soft",
            "--mvc-sources",
            "next",
            "--mvc-pose",
            "student",
            "--gamma",
            "0.2",
        ])
        .train_config(dir.path(), false)
        .unwrap();
        assert!(config.method.distillation && !config.model.offset_refinement);
        assert_eq!(config.method.mask, MaskKind::Soft);
        assert_eq!(config.method.sources, MvcSources::Next);
        assert!(!config.method.teacher_pose);
        assert_eq!(config.method.gamma, 0.2);
        let config = parse(&[
            "--split",
            split,
            "--method",
            "baseline",
            "--distillation",
            "on",
        ])
        .train_config(dir.path(), false)
        .unwrap();
        assert!(config.method.distillation && !config.model.offset_refinement);
    }

    #[test]
    fn splits_resolve_by_name_and_errors_are_clear() {
        let dir = tempfile::tempdir().unwrap();
        let named = dir.path().join("splits/eigen_zhou/train_files.txt");
        std::fs::create_dir_all(named.parent().unwrap()).unwrap();
        std::fs::write(&named, "").unwrap();
        assert_eq!(resolve_split(dir.path(), "eigen_zhou").unwrap(), named);
        let err = resolve_split(dir.path(), "nope").unwrap_err().to_string();
        assert!(err.contains("split `nope` is neither a file nor"), "{err}");
        let err = config_error(dir.path(), &["--split", "eigen_zhou", "--height", "100"]);
        assert!(err.contains("multiples of 32"), "{err}");
    }

    #[test]
    fn resume_refuses_configuration_changes() {
        let config = TrainConfig::paper("d".into(), "s".into());
        let flags = [
            ["--height", "64"],
            ["--mask", "soft"],
            ["--no-augment", ""],
            ["--encoder", "swin-tiny"],
            ["--decoder", "hr"],
        ];
        for flag in flags {
            let args = ["coordinator", "--resume", flag[0], flag[1]];
            let err = Args::try_parse_from(args.iter().filter(|a| !a.is_empty())).unwrap_err();
            assert_eq!(err.kind(), clap::error::ErrorKind::ArgumentConflict);
            assert!(err.to_string().contains(flag[0]), "{err}");
        }
        let resumed = parse(&["--resume", "--epochs", "5", "--teacher-precision", "f16"])
            .resume_config(config)
            .unwrap();
        assert_eq!(resumed.epochs, 5);
        assert_eq!(resumed.method.teacher_precision, Some(Precision::F16));
    }

    #[test]
    fn gpus_place_one_worker_each_and_must_match_workers() {
        let (dir, split) = split_file();
        let split = split.as_str();
        let config = parse(&["--spawn-local", "--split", split, "--gpus", "0,1,2,3"])
            .train_config(dir.path(), false)
            .unwrap();
        assert_eq!(config.workers, 4);
        let err = config_error(
            dir.path(),
            &[
                "--spawn-local",
                "--split",
                split,
                "--gpus",
                "0,1",
                "--workers",
                "3",
            ],
        );
        assert!(
            err.contains("--gpus lists 2 devices for 3 workers"),
            "{err}"
        );
        let err = Args::try_parse_from(["coordinator", "--gpus", "0"]).unwrap_err();
        assert_eq!(err.kind(), clap::error::ErrorKind::MissingRequiredArgument);
    }

    #[test]
    fn monodepth2_optimizer_and_schedule() {
        let (dir, split) = split_file();
        let split = split.as_str();
        let args = [
            "--split",
            split,
            "--method",
            "baseline",
            "--optimizer",
            "adam",
        ];
        let config = parse(&[&args[..], &["--scheduler", "step"]].concat())
            .train_config(dir.path(), false)
            .unwrap();
        assert_eq!(config.optimizer.weight_decay, 0.0);
        assert_eq!(config.optimizer.schedule.lr(1e-4, 14), 1e-4);
        assert!((config.optimizer.schedule.lr(1e-4, 15) - 1e-5).abs() < 1e-20);
        let config = parse(&[
            "--split",
            split,
            "--scheduler",
            "step",
            "--scheduler-step-size",
            "3",
        ])
        .train_config(dir.path(), false)
        .unwrap();
        assert_eq!(config.optimizer.weight_decay, 1e-2);
        assert!(config.optimizer.schedule.lr(1.0, 3) < 1.0);
        let err = config_error(
            dir.path(),
            &[
                "--split",
                split,
                "--scheduler",
                "exponential",
                "--scheduler-step-size",
                "3",
            ],
        );
        assert!(err.contains("applies to --scheduler step"), "{err}");
    }

    #[test]
    fn bad_numbers_and_backends_are_refused_naming_the_flag() {
        let refused = [
            (["--lr", "nan"], "must be a finite number"),
            (["--lr", "-1"], "must be above 0"),
            (["--lr", "0"], "must be above 0"),
            (["--gamma", "inf"], "must be a finite number"),
            (["--alpha", "-0.5"], "must be at least 0"),
            (["--beta", "four"], "invalid float literal"),
            (["--backend", "tpu"], "[possible values: cpu, cuda, wgpu]"),
            (["--register-timeout", "0"], "must be at least 1"),
            (["--heartbeat-timeout", "0"], "must be at least 1"),
            (["--keep-last", "0"], "must be at least 1"),
        ];
        for ([flag, value], why) in refused {
            let err = Args::try_parse_from(["coordinator", flag, value]).unwrap_err();
            use clap::error::ErrorKind::{InvalidValue, ValueValidation};
            assert!(
                matches!(err.kind(), ValueValidation | InvalidValue),
                "{err}"
            );
            let message = err.to_string();
            assert!(message.contains(&format!("'{flag} <")), "{message}");
            assert!(message.contains(why), "{message}");
        }
        let args = parse(&["--lr", "2e-4", "--gamma", "0", "--backend", "cuda"]);
        assert_eq!((args.lr, args.gamma), (Some(2e-4), Some(0.0)));
        assert_eq!(args.backend, "cuda");
        assert_eq!(parse(&["--keep-last", "3"]).keep_last, NonZeroUsize::new(3));
    }

    /// --method picks the decoder (the paper's is HR-Depth's) unless --decoder says; the
    /// encoder is ResNet18 unless --encoder says.
    #[test]
    fn encoder_and_decoder_follow_the_method_and_the_flags() {
        let (dir, split) = split_file();
        let config = |args: &[&str]| {
            let mut args = args.to_vec();
            args.extend(["--split", split.as_str()]);
            parse(&args).train_config(dir.path(), false).unwrap().model
        };
        let paper = config(&[]);
        assert_eq!((paper.encoder, paper.decoder), (None, Decoder::Hr));
        let baseline = config(&["--method", "baseline"]);
        assert_eq!(
            (baseline.encoder, baseline.decoder),
            (None, Decoder::Monodepth2)
        );
        let chosen = config(&[
            "--method",
            "baseline",
            "--encoder",
            "mpvit-small",
            "--decoder",
            "hr",
        ]);
        assert_eq!(
            (chosen.encoder, chosen.decoder),
            (Some(Encoder::MpvitSmall), Decoder::Hr)
        );
    }

    #[test]
    fn a_configuration_from_a_checkpoint_is_checked_too() {
        let mut config = TrainConfig::paper("d".into(), "s".into());
        config.optimizer.lr = -1.0;
        let err = parse(&["--resume"]).resume_config(config).unwrap_err();
        assert!(
            err.to_string()
                .contains("--lr must be a finite number above 0"),
            "{err}"
        );
    }

    #[test]
    fn a_config_file_is_the_base_and_flags_override_it() {
        let (dir, split) = split_file();
        let file = dir.path().join("run.toml");
        let recorded = TrainConfig::paper(dir.path().into(), split.into());
        let mut text = crate::config_file::to_toml(&recorded);
        text = text.replace("batch_size = 12", "batch_size = 5");
        std::fs::write(&file, text).unwrap();
        let file = file.to_str().unwrap();
        let config = parse(&["--config", file])
            .file_config(file.as_ref())
            .unwrap();
        assert_eq!(config.batch_size, 5);
        assert!(config.method.distillation && config.augment);
        let config = parse(&["--config", file, "--batch-size", "3", "--no-augment"])
            .file_config(file.as_ref())
            .unwrap();
        assert_eq!((config.batch_size, config.augment), (3, false));
        let err = Args::try_parse_from(["coordinator", "--config", file, "--method", "baseline"])
            .unwrap_err();
        assert_eq!(err.kind(), clap::error::ErrorKind::ArgumentConflict);
    }
}
