//! Command-line interface.

use std::net::SocketAddr;
use std::num::{IntErrorKind, NonZeroU64, NonZeroUsize, ParseIntError};
use std::path::{Path, PathBuf};
use std::str::FromStr;

use anyhow::{Context, Result, anyhow, bail};
use clap::builder::{PossibleValuesParser, TypedValueParser};
use clap::parser::ValueSource;
use clap::{ArgMatches, CommandFactory, FromArgMatches, Parser, ValueEnum};
use config::pretrained_urls::{TORCHVISION_RESNET18_URL, official_url};
use config::weights_folder::{FolderKind, WeightsFolder};
use config::{
    AllreduceDtype, ArchitectureError, BackendKind, CheckTest, Decoder, Encoder, LossConfig,
    LossConfigError, MaskKind, Method, MvcSources, Precision, TeacherWeights, TrainConfig, Variant,
};

use crate::presets::{MvcPose, Optimizer, Preset, Scheduler, Switch};
use crate::run_folder::{Record, RunFolder};
use proto::tls::TlsArgs;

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
    /// ones that do not are skipped, with the reason); the configuration comes from it.
    // What may still change, `Args::command` adds from RESUME_MAY_CHANGE.
    #[arg(long, help_heading = "Run")]
    pub resume: bool,
    /// Start a fresh run in an --out that holds one: removes its metrics.jsonl,
    /// checkpoints/, tensorboard/ and logs/ first (other files stay). Without it, such an
    /// --out is refused.
    #[arg(long, conflicts_with = "resume", help_heading = "Run")]
    pub overwrite: bool,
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
    /// Put the steps on TensorBoard and the progress line's loss every N steps: the first,
    /// then every N-th (Monodepth2's --log_frequency, 250 there); metrics.jsonl records every
    /// step whatever N is. 1 suits both a tiny demo, whose few steps would otherwise not show,
    /// and a long KITTI run, whose curves TensorBoard thins for display itself; raise it to
    /// keep the event files small. May change on --resume.
    #[arg(
        long,
        value_name = "N",
        default_value_t = NonZeroU64::MIN,
        value_parser = count::<NonZeroU64>,
        help_heading = "Run"
    )]
    pub log_frequency: NonZeroU64,
    /// Also checkpoint every N optimiser steps of the run inside epochs, as
    /// checkpoints/epoch-E-step-S (the epoch's end keeps its own); --resume continues from the
    /// newest, exactly. The ranks average their BatchNorm statistics there as at an epoch's
    /// end. May change on --resume [default: at epoch ends only].
    #[arg(long, value_name = "N", value_parser = count::<NonZeroU64>.map(NonZeroU64::get), help_heading = "Run")]
    pub save_every_steps: Option<u64>,
    /// Replace up to N lost workers and go on (elastic recovery): when a worker dies, the
    /// others keep the last step every replica completed, --spawn-local starts a worker in
    /// its place (a remote one is replaced by the next `worker` to register), which starts
    /// from a survivor's state, and the ring re-forms. The run ends bit-identical to one
    /// without the fault, at most the step in flight computed twice; the ranks average their
    /// BatchNorm statistics every step for it. A worker lost during a checkpoint ends the
    /// run (--resume continues). May change on --resume [default: 0, a lost worker ends
    /// the run].
    #[arg(long, value_name = "N", help_heading = "Run")]
    pub max_restarts: Option<u32>,
    /// Held-out split the workers validate on after every epoch (the photometric loss; with
    /// --val-gt the depth metrics too): a file, or NAME for DATA/splits/NAME/val_files.txt
    /// [default: val_files.txt beside the training split, when there is one].
    #[arg(long, conflicts_with = "no_validation", help_heading = "Run")]
    pub val_split: Option<String>,
    /// Ground truth of the validation split from `monodist export-gt --split VAL`: adds the
    /// Eigen depth metrics (abs_rel ... a3, median-scaled) to the validation.
    #[arg(long, conflicts_with = "no_validation", help_heading = "Run")]
    pub val_gt: Option<PathBuf>,
    /// No validation after the epochs.
    #[arg(long, help_heading = "Run")]
    pub no_validation: bool,

    /// File holding the run's shared secret (else $MONODIST_TOKEN; --spawn-local makes one).
    #[arg(long, help_heading = "Security")]
    pub token_file: Option<PathBuf>,
    #[command(flatten)]
    pub tls: TlsArgs,

    /// Start the workers on this machine (the `worker` binary next to this one).
    #[arg(long, help_heading = "Local workers")]
    pub spawn_local: bool,
    /// Backend of the local workers (which of them a worker has, it checks itself).
    #[arg(long, default_value = "cpu", value_parser = backends(), help_heading = "Local workers")]
    pub backend: String,
    /// Devices of the local workers, one worker each: `--gpus 0,1,2,3` starts four workers,
    /// one per device (ranks go by registration; the log says which rank runs where); a
    /// device may repeat (`0,0`: two workers share GPU 0). Sets --workers [default: every
    /// worker on device 0].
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
    #[arg(long, value_enum, help_heading = "Training")]
    pub preset: Option<Preset>,
    /// Baseline Monodepth2, or the paper's method.
    #[arg(long, value_enum, default_value = "paper", help_heading = "Training")]
    pub method: Method,
    /// KITTI raw root, or a dataset made by `monodist synth` (with --spawn-local and no
    /// --data: a synthetic dataset made once in the cache folder).
    #[arg(long, help_heading = "Training")]
    pub data: Option<PathBuf>,
    /// Training split: a file, or NAME for DATA/splits/NAME/train_files.txt.
    #[arg(long, help_heading = "Training")]
    pub split: Option<String>,
    #[arg(long, help_heading = "Training")]
    pub height: Option<usize>,
    #[arg(long, help_heading = "Training")]
    pub width: Option<usize>,
    /// The depth network's encoder; the pose network stays Monodepth2's ResNet18 [default:
    /// resnet18].
    #[arg(long, value_enum, help_heading = "Training")]
    pub encoder: Option<Encoder>,
    /// Stochastic depth in training of a transformer encoder's blocks: the last block's
    /// drop-path rate, earlier blocks' rising linearly from 0 (timm's) [default: 0.2 with an
    /// MPViT or Swin --encoder, as the SRD authors train; a ResNet has no blocks to drop].
    #[arg(
        long,
        value_name = "RATE",
        value_parser = non_negative_finite,
        help_heading = "Training"
    )]
    pub drop_path: Option<f64>,
    /// The depth network's decoder: `hr` (HR-Depth's, as the SRD authors train) or
    /// `monodepth2`, either with or without --offset-refinement [default: --method paper's
    /// hr with offset refinement, baseline's monodepth2 without].
    #[arg(long, value_enum, help_heading = "Training")]
    pub decoder: Option<Decoder>,
    /// Samples per worker per micro-batch.
    #[arg(long, help_heading = "Training")]
    pub batch_size: Option<usize>,
    /// Micro-batches each worker accumulates per optimiser step.
    #[arg(long, help_heading = "Training")]
    pub grad_accum: Option<usize>,
    #[arg(long, help_heading = "Training")]
    pub epochs: Option<usize>,
    /// Cap on optimiser steps per epoch.
    #[arg(long, help_heading = "Training")]
    pub steps: Option<usize>,
    #[arg(long, help_heading = "Training")]
    pub seed: Option<u64>,
    /// Base learning rate of the optimizer, above 0 [default: 1e-4].
    #[arg(
        long,
        value_parser = positive_finite,
        allow_negative_numbers = true,
        help_heading = "Training"
    )]
    pub lr: Option<f64>,
    /// `adam` (Monodepth2: no weight decay) or `adamw` (the paper: weight decay 1e-2)
    /// [default: adamw].
    #[arg(long, value_enum, help_heading = "Training")]
    pub optimizer: Option<Optimizer>,
    /// How the learning rate decays [default: exponential].
    #[arg(long, value_enum, help_heading = "Training")]
    pub scheduler: Option<Scheduler>,
    /// Epochs at the full rate before `--scheduler step` lowers it tenfold [default: 15].
    #[arg(long, requires = "scheduler", help_heading = "Training")]
    pub scheduler_step_size: Option<usize>,
    /// ImageNet weights of the --encoder: its official file, read as it is downloaded
    /// (torchvision's resnet18-f37072fd.pth or resnet50-0676ba61.pth from
    /// download.pytorch.org/models/, MPViT's mpvit_tiny.pth or mpvit_small.pth from
    /// github.com/youngwanLEE/MPViT, Swin's swin_tiny_patch4_window7_224_22k.pth from
    /// github.com/microsoft/Swin-Transformer), or safetensors under the same names. A ResNet18
    /// file builds the pose network's ResNet18 too, as Monodepth2 does. Every worker reads it
    /// from this path. The paper presets need it, or --from-scratch [default: random weights].
    #[arg(long, alias = "imagenet-weights", help_heading = "Training")]
    pub pretrained: Option<PathBuf>,
    /// Torchvision's ImageNet ResNet18 (resnet18-f37072fd.pth) for the pose network, where
    /// --pretrained is not a ResNet18 [default: --pretrained's file with a ResNet18 --encoder,
    /// else random weights].
    #[arg(long, help_heading = "Training")]
    pub pose_pretrained: Option<PathBuf>,
    /// Fine-tune: every network's weights from FOLDER, a checkpoint of this project
    /// (OUT/checkpoints/epoch-NNNN, whose architecture must be this run's) or a Monodepth2
    /// model (encoder.pth, depth.pth, pose_encoder.pth and pose.pth as its save_model writes
    /// them; or .safetensors under the same keys) for --method baseline's networks. The
    /// optimizer starts afresh, as Monodepth2's --load_weights_folder without adam.pth: an
    /// optimizer state in FOLDER is not read. Every worker reads it from this path; a paper
    /// --preset needs no --pretrained beside it [default: --pretrained's or random weights].
    #[arg(
        long,
        value_name = "FOLDER",
        conflicts_with_all = ["pretrained", "pose_pretrained"],
        help_heading = "Training"
    )]
    pub load_weights: Option<PathBuf>,
    /// Let a paper --preset train from random weights instead of ImageNet ones.
    #[arg(
        long,
        requires = "preset",
        conflicts_with_all = ["pretrained", "pose_pretrained", "load_weights"],
        help_heading = "Training"
    )]
    pub from_scratch: bool,
    /// No flips or colour jitter.
    #[arg(long, help_heading = "Training")]
    pub no_augment: bool,
    /// No 1e-5 noise on the auto-mask's identity terms.
    #[arg(long, help_heading = "Training")]
    pub no_tie_break_noise: bool,
    /// Skip split lines whose frames are missing.
    #[arg(long, help_heading = "Training")]
    pub skip_missing: bool,
    /// Skip samples whose images cannot be decoded.
    #[arg(long, help_heading = "Training")]
    pub skip_bad: bool,

    /// Number format of the frozen teacher's forward passes: f16 moves half the bytes of the
    /// method's costliest part on a GPU (on the CPU backend it is slower); depths, poses and
    /// the multiview check stay f32 [default: f32].
    #[arg(long, value_enum, help_heading = "Training")]
    pub teacher_precision: Option<Precision>,
    /// The format gradients travel in between workers: bf16 and f16 halve the all-reduce's
    /// bytes and round the gradient (the sums stay f32, every worker ends with the same
    /// bits); f16 stops the run on a gradient beyond 65504 [default: f32].
    #[arg(long, value_enum, help_heading = "Training")]
    pub allreduce_dtype: Option<AllreduceDtype>,

    /// Where the paper's text and the SRD authors' code differ, which step to run: `paper`,
    /// the rule as written, or `authors`, their trainer_single_gpu.py, which the published
    /// numbers came from (teacher in train mode on jittered frames, a check of source +1 per
    /// scale at 1x the mean geometric error, distillation over every pixel, ...; README's
    /// table lists each difference). `authors` sets --mvc-sources next, --mvc-pose student and
    /// --beta 1, which given flags override [default: paper].
    #[arg(long, value_enum, help_heading = "Method (ablations)")]
    pub variant: Option<Variant>,
    /// Self-reference distillation from the previous epoch's snapshot (default: --method's).
    #[arg(long, value_enum, help_heading = "Method (ablations)")]
    pub distillation: Option<Switch>,
    /// Two-stage distillation, the scheme the paper compares against: distil from the first
    /// epoch on from this frozen teacher (a finished run's checkpoint folder, or Monodepth2's
    /// model folder) instead of last epoch's weights. It must be the run's networks; every
    /// worker reads it from this path; the run records it with its digest, and refuses the
    /// folder once changed.
    #[arg(long, value_name = "FOLDER", help_heading = "Method (ablations)")]
    pub teacher_weights: Option<PathBuf>,
    /// Disparity offset refinement in the depth decoder (default: --method's).
    #[arg(long, value_enum, help_heading = "Method (ablations)")]
    pub offset_refinement: Option<Switch>,
    /// Which teacher pixels the distillation trusts, or (self-discovered) how the teacher's
    /// depth consistency weights the photometric loss [default: hard].
    #[arg(long, value_enum, help_heading = "Method (ablations)")]
    pub mask: Option<MaskKind>,
    /// Source frames of the multiview check [default: both].
    #[arg(long, value_enum, help_heading = "Method (ablations)")]
    pub mvc_sources: Option<MvcSources>,
    /// Pose of the multiview check [default: teacher].
    #[arg(long, value_enum, help_heading = "Method (ablations)")]
    pub mvc_pose: Option<MvcPose>,
    /// Hard mask: keep pixels whose reprojection error is below alpha x its image mean [default: 4].
    #[arg(
        long,
        value_parser = non_negative_finite,
        allow_negative_numbers = true,
        help_heading = "Method (ablations)"
    )]
    pub alpha: Option<f64>,
    /// Hard mask: keep pixels whose geometric error is below beta x its image mean [default: 4].
    #[arg(
        long,
        value_parser = non_negative_finite,
        allow_negative_numbers = true,
        help_heading = "Method (ablations)"
    )]
    pub beta: Option<f64>,
    /// Weight of the distillation loss from the second epoch on [default: 0.1].
    #[arg(
        long,
        value_parser = non_negative_finite,
        allow_negative_numbers = true,
        help_heading = "Method (ablations)"
    )]
    pub gamma: Option<f64>,

    #[command(flatten)]
    pub loss: LossFlags,
}

/// Monodepth2's loss options, under its names; each overrides the method's setting.
#[derive(Debug, clap::Args)]
#[command(next_help_heading = "Loss (Monodepth2's options)")]
pub struct LossFlags {
    /// Minimum over the warped sources alone, without the auto-mask that drops pixels which
    /// do not move between frames.
    #[arg(long)]
    pub disable_automasking: bool,
    /// The L1 error alone as the photometric error, without SSIM.
    #[arg(long)]
    pub no_ssim: bool,
    /// Average the sources' errors per pixel instead of taking their minimum.
    #[arg(long)]
    pub avg_reprojection: bool,
    /// Weight of the edge-aware disparity smoothness at scale 0; scale s uses it / 2^s
    /// [default: 1e-3].
    #[arg(
        long,
        value_parser = non_negative_finite,
        allow_negative_numbers = true
    )]
    pub disparity_smoothness: Option<f64>,
    /// Decoder scales the loss uses, 0 the full resolution: `--scales 0` or `--scales 0,1,2,3`
    /// (also `--scales 0 1 2 3`, as Monodepth2) [default: 0,1,2,3].
    #[arg(
        long,
        value_delimiter = ',',
        num_args = 1..
    )]
    pub scales: Vec<usize>,
    /// Depth of the network's largest disparity, in its up-to-scale units [default: 0.1].
    #[arg(
        long,
        value_parser = positive_finite,
        allow_negative_numbers = true
    )]
    pub min_depth: Option<f64>,
    /// Depth of the network's smallest disparity [default: 100].
    #[arg(
        long,
        value_parser = positive_finite,
        allow_negative_numbers = true
    )]
    pub max_depth: Option<f64>,
}

impl LossFlags {
    /// The options given, over `loss`.
    fn apply(&self, loss: &mut LossConfig) {
        loss.automasking &= !self.disable_automasking;
        loss.ssim &= !self.no_ssim;
        loss.avg_reprojection |= self.avg_reprojection;
        set(&mut loss.disparity_smoothness, self.disparity_smoothness);
        if !self.scales.is_empty() {
            loss.scales = self.scales.clone();
        }
        set(&mut loss.min_depth, self.min_depth);
        set(&mut loss.max_depth, self.max_depth);
    }
}

/// The flags of what a checkpoint records that --resume may still change: the run's length
/// and width, how often it checkpoints and may restart, what it validates on, the teacher's
/// and the all-reduce's number formats, and what becomes of missing or bad input. Every other flag under
/// CONFIGURATION_HEADINGS is refused with --resume, since the checkpoint's configuration
/// holds it; `--help` lists these under --resume.
pub const RESUME_MAY_CHANGE: [&str; 12] = [
    "epochs",
    "steps",
    "workers",
    "save-every-steps",
    "max-restarts",
    "val-split",
    "val-gt",
    "no-validation",
    "teacher-precision",
    "allreduce-dtype",
    "skip-missing",
    "skip-bad",
];

/// The dataset `--print-config` names when none is given.
pub const PLACEHOLDER_DATA: &str = "KITTI";

/// The help headings of the flags that make the run's configuration (what a checkpoint
/// records); the others say how this process serves the run.
const CONFIGURATION_HEADINGS: [&str; 3] = [
    "Training",
    "Method (ablations)",
    "Loss (Monodepth2's options)",
];

impl Args {
    /// The command line as clap defines it, the help of --resume naming what may change.
    pub fn command() -> clap::Command {
        let may_change = RESUME_MAY_CHANGE.map(|flag| format!("--{flag}")).join(", ");
        <Self as CommandFactory>::command().mut_arg("resume", |arg| {
            let help = arg.get_help().map(ToString::to_string).unwrap_or_default();
            arg.help(format!(
                "{help}. Only {may_change} may change (inside an epoch not --workers or --steps)."
            ))
        })
    }

    /// This process's arguments, parsed and checked against --resume (exits with clap's
    /// message on an error, as `Parser::parse` does).
    pub fn parse_checked() -> Self {
        Self::try_parse_checked_from(std::env::args_os()).unwrap_or_else(|e| e.exit())
    }

    /// `args` parsed, each flag given beside --resume checked against RESUME_MAY_CHANGE.
    pub fn try_parse_checked_from<I, T>(args: I) -> Result<Self, clap::Error>
    where
        I: IntoIterator<Item = T>,
        T: Into<std::ffi::OsString> + Clone,
    {
        let mut command = Self::command();
        let matches = command
            .try_get_matches_from_mut(args)
            .map_err(|e| with_monodepth2_hint(e, &mut command))?;
        refuse_recorded_flags_on_resume(&mut command, &matches)?;
        Self::from_arg_matches(&matches).map_err(|e| e.format(&mut command))
    }

    /// The configuration of a fresh run: method, then preset, then explicit flags.
    /// `data` is --data or the demo dataset.
    pub fn train_config(&self, data: &Path, demo: bool) -> Result<TrainConfig> {
        let split = match (&self.split, demo) {
            (Some(split), _) => resolve_split(data, split, SplitPart::Train)?,
            (None, true) => resolve_split(data, "synth", SplitPart::Train)?,
            (None, false) => bail!("--split is required with --data (e.g. --split eigen_zhou)"),
        };
        let mut config = self.method.config(data.to_path_buf(), split);
        config.val_split = beside(&config.split, SplitPart::Val);
        let preset = self.preset.or(demo.then_some(Preset::Demo));
        if let Some(preset) = preset {
            preset.apply(&mut config);
        }
        let config = self.with_flags(config)?;
        // Weights from a folder replace ImageNet's.
        if let Some(preset) = preset.filter(|p| p.trains_from_imagenet())
            && !self.from_scratch
            && config.load_weights.is_none()
        {
            require_pretrained(preset, &config)?;
        }
        Ok(config)
    }

    /// What --print-config shows without --data or --config: the method's and preset's
    /// configuration with the flags over it, on [`PLACEHOLDER_DATA`] and its split, which a
    /// run must replace.
    pub fn placeholder_config(&self) -> Result<TrainConfig> {
        let split = Path::new(PLACEHOLDER_DATA).join("splits/eigen_zhou/train_files.txt");
        let mut config = self.method.config(PLACEHOLDER_DATA.into(), split);
        if let Some(preset) = self.preset {
            preset.apply(&mut config);
        }
        self.with_flags(config)
    }

    /// A fresh run's configuration from --config FILE, with the flags given beside it.
    pub fn file_config(&self, file: &Path) -> Result<TrainConfig> {
        // A value out of range in the file is named where it is written.
        let mut config = crate::config_file::read(file, check_ranges)?;
        if let Some(data) = &self.data {
            config.data = data.clone();
        }
        if let Some(split) = &self.split {
            config.split = resolve_split(&config.data, split, SplitPart::Train)?;
        }
        self.with_flags(config)
    }

    /// `config` with every flag given applied over it, checked.
    fn with_flags(&self, mut config: TrainConfig) -> Result<TrainConfig> {
        set(&mut config.height, self.height);
        set(&mut config.width, self.width);
        // A chosen encoder brings its drop-path rate; a configuration file's stands otherwise.
        if let Some(encoder) = self.encoder {
            config.model.set_encoder(encoder);
        }
        set(&mut config.model.drop_path, self.drop_path);
        set(&mut config.model.decoder, self.decoder);
        set(&mut config.batch_size, self.batch_size);
        set(&mut config.grad_accum, self.grad_accum);
        set(&mut config.seed, self.seed);
        set(&mut config.optimizer.lr, self.lr);
        self.apply_optimizer(&mut config)?;
        set(&mut config.pretrained, self.pretrained.clone().map(Some));
        set(
            &mut config.pose_pretrained,
            self.pose_pretrained.clone().map(Some),
        );
        set(
            &mut config.load_weights,
            self.load_weights.clone().map(Some),
        );
        // Switches only turn their setting one way, so a file's setting stands without them.
        config.augment &= !self.no_augment;
        config.tie_break_noise &= !self.no_tie_break_noise;
        self.apply_method_switches(&mut config);
        if let Some(dir) = &self.teacher_weights {
            let teacher = TeacherWeights::record(dir)
                .with_context(|| format!("--teacher-weights {}", dir.display()))?;
            config.method.teacher_weights = Some(teacher);
        }
        if self.alpha.is_some() && config.method.rules().check_test == CheckTest::GeometricOverAll {
            bail!(
                "--alpha is the paper's reprojection threshold; --variant authors' multiview \
                 check has no reprojection test (its geometric one is --beta)"
            );
        }
        self.loss.apply(&mut config.loss);
        self.apply_run_shape(&mut config)?;
        refuse_unoffered_resnet(&config)?;
        validate(&config)?;
        self.check_gpus(&config)?;
        Ok(config)
    }

    /// On --resume: the checkpoint's configuration, with the run's shape as given (clap has
    /// refused every flag that would change the rest).
    pub fn resume_config(&self, mut config: TrainConfig) -> Result<TrainConfig> {
        self.apply_run_shape(&mut config)?;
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
                .unwrap_or_else(|| RunFolder::new(&self.out).path(Record::TensorBoard)),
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
        if let Some(variant) = self.variant {
            method.set_variant(variant);
        }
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

    /// What may differ between a run and its resumption (RESUME_MAY_CHANGE): how long, how
    /// wide, how fast, in what formats, what it is validated on, and what becomes of bad
    /// input.
    fn apply_run_shape(&self, config: &mut TrainConfig) -> Result<()> {
        if self.no_validation {
            (config.val_split, config.val_gt) = (None, None);
        }
        if let Some(split) = &self.val_split {
            config.val_split = Some(resolve_split(&config.data, split, SplitPart::Val)?);
        }
        set(&mut config.val_gt, self.val_gt.clone().map(Some));
        let one_per_gpu = (!self.gpus.is_empty()).then_some(self.gpus.len());
        set(&mut config.workers, self.workers.or(one_per_gpu));
        set(
            &mut config.method.teacher_precision,
            self.teacher_precision.map(Some),
        );
        set(&mut config.allreduce_dtype, self.allreduce_dtype);
        set(&mut config.epochs, self.epochs);
        set(
            &mut config.save_every_steps,
            self.save_every_steps.map(Some),
        );
        set(&mut config.max_restarts, self.max_restarts);
        if self.steps.is_some() {
            config.steps_per_epoch = self.steps;
        }
        // Switches only turn their setting one way, so a recorded setting stands without them.
        config.skip_missing |= self.skip_missing;
        config.skip_bad |= self.skip_bad;
        Ok(())
    }
}

/// Monodepth2's flags whose counterparts here have another name (those that only change
/// `_` to `-` are found by spelling).
const MONODEPTH2_FLAGS: [(&str, &str); 9] = [
    ("num-layers", "--encoder resnet18|resnet50"),
    ("data-path", "--data"),
    ("log-dir", "--out (the run's folder: LOG_DIR/MODEL_NAME)"),
    ("model-name", "--out (the run's folder: LOG_DIR/MODEL_NAME)"),
    ("learning-rate", "--lr"),
    ("num-epochs", "--epochs"),
    ("load-weights-folder", "--load-weights"),
    (
        "weights-init",
        "--pretrained FILE (ImageNet weights) or --from-scratch",
    ),
    ("no-cuda", "--backend cpu"),
];

/// clap's error for an unknown flag, with its name here when it is one of Monodepth2's.
fn with_monodepth2_hint(error: clap::Error, command: &mut clap::Command) -> clap::Error {
    use clap::error::{ContextKind, ContextValue, ErrorKind};
    let Some(ContextValue::String(given)) = error.get(ContextKind::InvalidArg) else {
        return error;
    };
    let name = given.trim_start_matches('-');
    let name = name
        .split_once('=')
        .map_or(name, |(name, _)| name)
        .replace('_', "-");
    let ours = MONODEPTH2_FLAGS
        .iter()
        .find(|(theirs, _)| *theirs == name)
        .map(|(_, ours)| ours.to_string())
        .or_else(|| {
            let spelled = command.get_arguments().any(|a| a.get_long() == Some(&name));
            (spelled && given.contains('_')).then(|| format!("--{name}"))
        });
    match (error.kind(), ours) {
        (ErrorKind::UnknownArgument, Some(ours)) => command.error(
            ErrorKind::UnknownArgument,
            format!("unexpected argument '{given}': Monodepth2's {given} is {ours} here"),
        ),
        _ => error,
    }
}

/// With --resume, the first flag given that the checkpoint's configuration holds and
/// RESUME_MAY_CHANGE does not name, as an error that says what may change.
fn refuse_recorded_flags_on_resume(
    command: &mut clap::Command,
    matches: &ArgMatches,
) -> Result<(), clap::Error> {
    if !matches.get_flag("resume") {
        return Ok(());
    }
    let recorded = command.get_arguments().find(|arg| {
        let long = arg.get_long().unwrap_or_default();
        arg.get_help_heading()
            .is_some_and(|heading| CONFIGURATION_HEADINGS.contains(&heading))
            && !RESUME_MAY_CHANGE.contains(&long)
            && matches.value_source(arg.get_id().as_str()) == Some(ValueSource::CommandLine)
    });
    let Some(flag) = recorded.and_then(|arg| arg.get_long()).map(str::to_owned) else {
        return Ok(());
    };
    let may_change = RESUME_MAY_CHANGE.map(|flag| format!("--{flag}")).join(", ");
    Err(command.error(
        clap::error::ErrorKind::ArgumentConflict,
        format!(
            "--{flag} cannot change on --resume: the run's configuration comes from its \
             checkpoint. --resume may change {may_change}; to train otherwise, start a new run \
             from the checkpoint's weights (--load-weights) with its configuration file \
             (--config CHECKPOINT/config.json) and the flags to change."
        ),
    ))
}

fn set<T>(field: &mut T, value: Option<T>) {
    if let Some(v) = value {
        *field = v;
    }
}

/// A paper preset trains both encoders from ImageNet weights, as the paper does: refuse to
/// start without their files, saying where the official ones are downloaded from.
fn require_pretrained(preset: Preset, config: &TrainConfig) -> Result<()> {
    let mut missing = Vec::new();
    if config.pretrained.is_none() {
        missing.push(format!(
            "--pretrained FILE, the depth encoder's official ImageNet weights ({})",
            official_url(&config.model)
        ));
    }
    if config.pose_pretrained.is_none() && !config.pretrained_serves_pose() {
        missing.push(format!(
            "--pose-pretrained FILE, torchvision's ResNet18 for the pose network \
             ({TORCHVISION_RESNET18_URL})"
        ));
    }
    if missing.is_empty() {
        return Ok(());
    }
    let name = preset.to_possible_value().expect("presets are named");
    bail!(
        "--preset {} trains from ImageNet weights, as the paper does: give {}, or \
         --from-scratch to start from random weights",
        name.get_name(),
        missing.join(" and ")
    )
}

/// Which part of a split folder a file is.
#[derive(Clone, Copy)]
enum SplitPart {
    Train,
    Val,
}

impl SplitPart {
    /// Monodepth2's file name of the part.
    fn file_name(self) -> &'static str {
        match self {
            SplitPart::Train => "train_files.txt",
            SplitPart::Val => "val_files.txt",
        }
    }
}

/// A split file, or a split name under `data/splits/`.
fn resolve_split(data: &Path, split: &str, part: SplitPart) -> Result<PathBuf> {
    let as_file = PathBuf::from(split);
    if as_file.is_file() {
        return Ok(as_file);
    }
    let named = data.join("splits").join(split).join(part.file_name());
    if named.is_file() {
        return Ok(named);
    }
    bail!("split `{split}` is neither a file nor {}", named.display())
}

/// The `part` file beside a split file, if there is one with lines.
fn beside(split: &Path, part: SplitPart) -> Option<PathBuf> {
    let path = split.with_file_name(part.file_name());
    let has_lines = std::fs::metadata(&path).is_ok_and(|m| m.is_file() && m.len() > 0);
    (has_lines && path != split).then_some(path)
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
    PossibleValuesParser::new(BackendKind::ALL.map(BackendKind::name))
}

/// A fresh configuration without `encoder` (as recorded before it was a choice) trains the
/// ResNet of `depth_layers`: only those an --encoder offers. (A run recorded with another
/// still resumes.)
fn refuse_unoffered_resnet(config: &TrainConfig) -> Result<()> {
    let offered = [Encoder::Resnet18, Encoder::Resnet50]
        .iter()
        .any(|e| e.resnet_layers() == Some(config.model.depth_layers));
    if config.model.encoder.is_none() && !offered {
        bail!(
            "model.depth_layers = {} is not an encoder this version trains: set model.encoder \
             (--encoder resnet18|resnet50|mpvit-tiny|mpvit-small|swin-tiny) instead",
            config.model.depth_layers
        );
    }
    Ok(())
}

/// A setting outside its range: the flag that sets it and its key in a configuration file.
#[derive(Debug, thiserror::Error)]
#[error("{flag} {message}")]
pub struct RangeError {
    pub flag: &'static str,
    pub key: &'static str,
    pub message: String,
}

/// The settings that must be positive, or non-negative, or finite.
fn check_ranges(config: &TrainConfig) -> Result<(), RangeError> {
    let positive = [
        ("--workers", "workers", config.workers),
        ("--batch-size", "batch_size", config.batch_size),
        ("--grad-accum", "grad_accum", config.grad_accum),
        ("--epochs", "epochs", config.epochs),
        (
            "--steps",
            "steps_per_epoch",
            config.steps_per_epoch.unwrap_or(1),
        ),
        (
            "--save-every-steps",
            "save_every_steps",
            config.save_every_steps.unwrap_or(1) as usize,
        ),
    ];
    for (flag, key, value) in positive {
        if value == 0 {
            let message = "must be at least 1".to_string();
            return Err(RangeError { flag, key, message });
        }
    }
    let lr = config.optimizer.lr;
    if !(lr.is_finite() && lr > 0.0) {
        let message = format!("must be a finite number above 0 (got {lr})");
        return Err(RangeError {
            flag: "--lr",
            key: "optimizer.lr",
            message,
        });
    }
    let method = &config.method;
    let weights = [
        ("--alpha", "method.alpha", method.alpha),
        ("--beta", "method.beta", method.beta),
        ("--gamma", "method.gamma", method.gamma),
        (
            "--disparity-smoothness",
            "loss.disparity_smoothness",
            config.loss.disparity_smoothness,
        ),
    ];
    for (flag, key, value) in weights {
        if !(value.is_finite() && value >= 0.0) {
            let message = format!("must be a finite number of at least 0 (got {value})");
            return Err(RangeError { flag, key, message });
        }
    }
    Ok(())
}

/// The configuration as a whole: flags are checked as clap reads them, but presets and, on
/// --resume, a checkpoint's config.json reach here without clap.
fn validate(config: &TrainConfig) -> Result<()> {
    check_ranges(config)?;
    config
        .model
        .check(config.height, config.width)
        .map_err(|err| match err {
            ArchitectureError::Size { .. } => anyhow!("--height and --width: {err}"),
            other => anyhow!(other),
        })?;
    config.loss.check().map_err(|err| match err {
        LossConfigError::DepthRange { .. } => anyhow!("--min-depth and --max-depth: {err}"),
        _ => anyhow!("--scales: {err}"),
    })?;
    config.method.check(&config.loss)?;
    if config.val_gt.is_some() && config.val_split.is_none() {
        bail!("--val-gt needs a validation split (--val-split)");
    }
    let files = [
        ("--val-split", &config.val_split),
        ("--val-gt", &config.val_gt),
        ("--pretrained", &config.pretrained),
        ("--pose-pretrained", &config.pose_pretrained),
    ];
    for (flag, path) in files {
        if let Some(path) = path {
            std::fs::metadata(path).with_context(|| format!("{flag} {}", path.display()))?;
        }
    }
    if let Some(dir) = &config.load_weights {
        check_load_weights(dir, config)
            .with_context(|| format!("--load-weights {}", dir.display()))?;
    }
    if let Some(teacher) = &config.method.teacher_weights {
        check_frozen_teacher(teacher, config)
            .with_context(|| format!("--teacher-weights {}", teacher.folder.display()))?;
    }
    Ok(())
}

/// The recorded teacher's folder holds what it held when the run began, and the run's
/// networks (a checkpoint verified against its manifest, as --resume verifies one).
fn check_frozen_teacher(teacher: &TeacherWeights, config: &TrainConfig) -> Result<()> {
    let folder = teacher.verify()?;
    folder.check_fits(&config.model)?;
    if let FolderKind::Checkpoint(_) = folder.kind {
        crate::checkpoint::load(&teacher.folder)?;
    }
    Ok(())
}

/// The --load-weights folder holds this run's networks (a checkpoint verified against its
/// manifest, as --resume verifies one), and is the only source of initial weights.
fn check_load_weights(dir: &Path, config: &TrainConfig) -> Result<()> {
    if config.pretrained.is_some() || config.pose_pretrained.is_some() {
        bail!("it gives every network's weights: drop --pretrained and --pose-pretrained");
    }
    let folder = WeightsFolder::open(dir)?;
    folder.check_fits(&config.model)?;
    if let FolderKind::Checkpoint(_) = folder.kind {
        crate::checkpoint::load(dir)?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn parse(args: &[&str]) -> Args {
        Args::try_parse_checked_from(std::iter::once("coordinator").chain(args.iter().copied()))
            .unwrap()
    }

    /// Why a fresh run's configuration from `args` on `data` is refused.
    fn config_error(data: &Path, args: &[&str]) -> String {
        parse(args)
            .train_config(data, false)
            .unwrap_err()
            .to_string()
    }

    /// A fresh run's configuration from `args` on `data`'s `split`.
    fn config_on(data: &Path, split: &str, args: &[&str]) -> Result<TrainConfig> {
        parse(&[args, &["--split", split]].concat()).train_config(data, false)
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
    fn a_value_out_of_range_in_a_config_file_is_named_by_file_line_and_key() {
        let dir = tempfile::tempdir().unwrap();
        let file = dir.path().join("run.toml");
        let text = "data = \"d\"\nsplit = \"s\"\n\n[optimizer]\nlr = -1.0\n";
        std::fs::write(&file, text).unwrap();
        let error = parse(&[]).file_config(&file).unwrap_err().to_string();
        assert!(
            error.ends_with("run.toml:5: `optimizer.lr`: must be a finite number above 0 (got -1)"),
            "{error}"
        );
    }

    #[test]
    fn monodepth2_flags_are_answered_with_their_names_here() {
        let error = |flag: &str| {
            Args::try_parse_checked_from(["coordinator", flag, "50"])
                .unwrap_err()
                .to_string()
        };
        assert!(error("--num_layers").contains("is --encoder resnet18|resnet50 here"));
        assert!(error("--num-layers").contains("is --encoder resnet18|resnet50 here"));
        assert!(error("--learning_rate=1e-4").contains("is --lr here"));
        assert!(error("--batch_size").contains("--batch_size is --batch-size here"));
        assert!(!error("--no-such-flag").contains("Monodepth2"));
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
            "--from-scratch",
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
    fn monodepth2_loss_options_set_the_loss_and_bad_ones_name_their_flag() {
        let (dir, split) = split_file();
        let split = split.as_str();
        let config = parse(&["--split", split])
            .train_config(dir.path(), false)
            .unwrap();
        assert_eq!(config.loss, LossConfig::default());
        let config = parse(&[
            "--split",
            split,
            "--disable-automasking",
            "--no-ssim",
            "--avg-reprojection",
            "--disparity-smoothness",
            "0.01",
            "--scales",
            "0",
            "2",
            "--min-depth",
            "0.5",
            "--max-depth",
            "80",
        ])
        .train_config(dir.path(), false)
        .unwrap();
        let loss = &config.loss;
        assert!(!loss.automasking && !loss.ssim && loss.avg_reprojection);
        assert_eq!(loss.disparity_smoothness, 0.01);
        assert_eq!(loss.scales, [0, 2]);
        assert_eq!((loss.min_depth, loss.max_depth), (0.5, 80.0));
        let refused = [
            (
                &["--scales", "0,4"][..],
                "--scales: 4 is not a decoder scale",
            ),
            (
                &["--scales", "2,1"],
                "--scales: scales [2, 1] must be ascending",
            ),
            (
                &["--min-depth", "10", "--max-depth", "5"],
                "--min-depth and --max-depth",
            ),
        ];
        for (flags, message) in refused {
            let args: Vec<&str> = ["--split", split].iter().chain(flags).copied().collect();
            let err = config_error(dir.path(), &args);
            assert!(err.contains(message), "{flags:?}: {err}");
        }
    }

    #[test]
    fn validation_defaults_to_the_val_split_beside_the_training_split() {
        let dir = tempfile::tempdir().unwrap();
        let named = dir.path().join("splits/eigen_zhou");
        std::fs::create_dir_all(&named).unwrap();
        for file in ["train_files.txt", "val_files.txt"] {
            std::fs::write(named.join(file), "2011_09_26/drive 1 l\n").unwrap();
        }
        let config = |args: &[&str]| parse(args).train_config(dir.path(), false);
        let split = ["--split", "eigen_zhou"];
        let validated = config(&split).unwrap();
        assert_eq!(validated.val_split, Some(named.join("val_files.txt")));
        let none = config(&[&split[..], &["--no-validation"]].concat()).unwrap();
        assert_eq!(none.val_split, None);
        let gt = dir.path().join("val_gt.npz");
        let err = config(&[&split[..], &["--val-gt", gt.to_str().unwrap()]].concat());
        assert!(err.unwrap_err().to_string().starts_with("--val-gt "));
        std::fs::write(&gt, "").unwrap();
        let with_gt = config(&[&split[..], &["--val-gt", gt.to_str().unwrap()]].concat());
        assert_eq!(with_gt.unwrap().val_gt, Some(gt));
        // On --resume the validation may change, as the run's length may.
        let resumed = parse(&["--resume", "--no-validation"])
            .resume_config(validated)
            .unwrap();
        assert_eq!(resumed.val_split, None);
    }

    #[test]
    fn splits_resolve_by_name_and_errors_are_clear() {
        let dir = tempfile::tempdir().unwrap();
        let named = dir.path().join("splits/eigen_zhou/train_files.txt");
        std::fs::create_dir_all(named.parent().unwrap()).unwrap();
        std::fs::write(&named, "").unwrap();
        assert_eq!(
            resolve_split(dir.path(), "eigen_zhou", SplitPart::Train).unwrap(),
            named
        );
        let err = resolve_split(dir.path(), "nope", SplitPart::Train)
            .unwrap_err()
            .to_string();
        assert!(err.contains("split `nope` is neither a file nor"), "{err}");
        let err = config_error(dir.path(), &["--split", "eigen_zhou", "--height", "100"]);
        assert!(err.contains("multiples of 32"), "{err}");
    }

    /// A value each flag takes, for parsing it alone.
    fn some_value(arg: &clap::Arg) -> Option<String> {
        if !arg.get_action().takes_values() {
            return None;
        }
        let named = arg
            .get_possible_values()
            .first()
            .map(|v| v.get_name().to_owned());
        Some(named.unwrap_or_else(|| "1".into()))
    }

    #[test]
    fn resume_refuses_every_recorded_flag_but_the_ones_it_may_change() {
        let command = Args::command();
        for flag in RESUME_MAY_CHANGE {
            assert!(
                command.get_arguments().any(|a| a.get_long() == Some(flag)),
                "RESUME_MAY_CHANGE names --{flag}, which is no flag"
            );
        }
        let help = command.clone().render_long_help().to_string();
        assert!(help.contains("--epochs, --steps, --workers"), "{help}");
        let mut refused = 0;
        for arg in command.get_arguments() {
            let heading = arg.get_help_heading().unwrap_or_default();
            let long = arg.get_long().unwrap_or_default();
            if !CONFIGURATION_HEADINGS.contains(&heading) {
                continue;
            }
            let flag = format!("--{long}");
            let argv: Vec<String> = ["coordinator", "--resume", flag.as_str()]
                .map(String::from)
                .into_iter()
                .chain(some_value(arg))
                .collect();
            let parsed = Args::try_parse_checked_from(&argv);
            if RESUME_MAY_CHANGE.contains(&long) {
                assert!(parsed.is_ok(), "{argv:?}: {:?}", parsed.err());
                continue;
            }
            let err = parsed.expect_err(&flag);
            // A flag that needs another (--scheduler-step-size) is refused by clap first.
            if err.kind() == clap::error::ErrorKind::MissingRequiredArgument {
                continue;
            }
            assert_eq!(
                err.kind(),
                clap::error::ErrorKind::ArgumentConflict,
                "{err}"
            );
            let err = err.to_string();
            assert!(
                err.contains(&format!("{flag} cannot change on --resume")),
                "{err}"
            );
            assert!(err.contains("--resume may change --epochs"), "{err}");
            refused += 1;
        }
        // The method, the data, the sizes, the optimiser, the losses...
        assert!(refused > 30, "{refused} flags refused");
        let config = TrainConfig::paper("d".into(), "s".into());
        let resumed = parse(&[
            "--resume",
            "--epochs",
            "5",
            "--teacher-precision",
            "f16",
            "--allreduce-dtype",
            "bf16",
            "--skip-bad",
        ])
        .resume_config(config)
        .unwrap();
        assert_eq!(resumed.epochs, 5);
        assert_eq!(resumed.method.teacher_precision, Some(Precision::F16));
        assert_eq!(resumed.allreduce_dtype, AllreduceDtype::Bf16);
        assert!(resumed.skip_bad);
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
        let err = Args::try_parse_checked_from(["coordinator", "--gpus", "0"]).unwrap_err();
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
            (["--log-frequency", "0"], "must be at least 1"),
        ];
        for ([flag, value], why) in refused {
            let err = Args::try_parse_checked_from(["coordinator", flag, value]).unwrap_err();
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
        assert_eq!(parse(&[]).log_frequency.get(), 1);
        let resumed = parse(&["--resume", "--log-frequency", "250"]);
        assert_eq!(resumed.log_frequency.get(), 250);
    }

    /// --method picks the decoder (the paper's is HR-Depth's) unless --decoder says; the
    /// encoder is ResNet18 unless --encoder says.
    #[test]
    fn encoder_and_decoder_follow_the_method_and_the_flags() {
        let (dir, split) = split_file();
        let config = |args: &[&str]| config_on(dir.path(), &split, args).unwrap().model;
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

    /// A ResNet depth no --encoder offers is refused by its key, naming --encoder.
    #[test]
    fn a_resnet_no_encoder_offers_is_refused() {
        let mut config = TrainConfig::baseline("d".into(), "s".into());
        config.model.depth_layers = 34;
        let err = refuse_unoffered_resnet(&config).unwrap_err().to_string();
        assert!(
            err.contains("depth_layers = 34") && err.contains("--encoder"),
            "{err}"
        );
        config.model.depth_layers = 50;
        refuse_unoffered_resnet(&config).unwrap();
    }

    /// --print-config needs no dataset: the defaults print on placeholder paths.
    #[test]
    fn the_configuration_prints_without_a_dataset() {
        let config = parse(&["--method", "baseline", "--variant", "authors"])
            .placeholder_config()
            .unwrap();
        assert_eq!(config.data, Path::new(PLACEHOLDER_DATA));
        assert_eq!(config.method.variant, Variant::Authors);
        assert!(!config.method.distillation);
    }

    /// A transformer --encoder brings the authors' drop-path rate unless --drop-path says; a
    /// ResNet refuses one.
    #[test]
    fn drop_path_follows_the_encoder_unless_given() {
        let (dir, split) = split_file();
        let config = |args: &[&str]| config_on(dir.path(), &split, args);
        let rate = |args: &[&str]| config(args).unwrap().model.drop_path;
        assert_eq!(rate(&[]), 0.0);
        assert_eq!(rate(&["--encoder", "mpvit-small"]), 0.2);
        assert_eq!(rate(&["--encoder", "swin-tiny", "--drop-path", "0.1"]), 0.1);
        let err = config(&["--drop-path", "0.1"]).unwrap_err().to_string();
        assert!(err.contains("a ResNet encoder has none"), "{err}");
    }

    /// --variant authors sets the knobs its check decides, flags given beside it win, and the
    /// paper's reprojection threshold is refused there.
    #[test]
    fn the_authors_variant_sets_its_knobs_and_refuses_alpha() {
        let (dir, split) = split_file();
        let config = |args: &[&str]| config_on(dir.path(), &split, args);
        let method = config(&["--variant", "authors"]).unwrap().method;
        assert_eq!(method.variant, Variant::Authors);
        assert_eq!(
            (method.sources, method.teacher_pose, method.beta),
            (MvcSources::Next, false, 1.0)
        );
        let both = config(&["--variant", "authors", "--mvc-sources", "both"]).unwrap();
        assert_eq!(both.method.sources, MvcSources::Both);
        let err = config(&["--variant", "authors", "--alpha", "2"])
            .unwrap_err()
            .to_string();
        assert!(err.contains("no reprojection test"), "{err}");
    }

    /// The paper presets train from ImageNet weights: without the files they refuse to start,
    /// naming each missing flag and where its official file is downloaded, unless
    /// --from-scratch; the demo needs none.
    #[test]
    fn paper_presets_need_imagenet_weights_or_from_scratch() {
        let (dir, split) = split_file();
        let weights = dir.path().join("weights.pth");
        std::fs::write(&weights, "").unwrap();
        let weights = weights.to_str().unwrap();
        let preset = ["--preset", "paper-640x192", "--split", split.as_str()];
        fn joined<'a>(a: &[&'a str], b: &[&'a str]) -> Vec<&'a str> {
            [a, b].concat()
        }
        let refused = |args: &[&str]| config_error(dir.path(), &joined(&preset, args));
        let resnet = refused(&[]);
        assert!(resnet.starts_with("--preset paper-640x192 trains from ImageNet"));
        for part in [
            "--pretrained FILE",
            "https://download.pytorch.org/models/resnet18-f37072fd.pth",
            "--from-scratch",
        ] {
            assert!(resnet.contains(part), "{resnet}");
        }
        assert!(!resnet.contains("--pose-pretrained"), "{resnet}");
        let mpvit = refused(&["--encoder", "mpvit-small"]);
        assert!(mpvit.contains("mpvit_small.pth"), "{mpvit}");
        assert!(mpvit.contains("--pose-pretrained FILE"), "{mpvit}");
        let swin = refused(&["--encoder", "swin-tiny", "--pretrained", weights]);
        assert!(!swin.contains("--pretrained FILE"), "{swin}");
        assert!(swin.contains("--pose-pretrained FILE"), "{swin}");
        assert!(swin.contains("resnet18-f37072fd.pth"), "{swin}");

        let config = |args: &[&str]| parse(&joined(&preset, args)).train_config(dir.path(), false);
        let both = config(&["--pretrained", weights]).unwrap();
        assert_eq!(both.pretrained.as_deref(), Some(Path::new(weights)));
        assert_eq!(both.pose_pretrained_file(), Some(Path::new(weights)));
        let swin = config(&[
            "--encoder",
            "swin-tiny",
            "--pretrained",
            weights,
            "--pose-pretrained",
            weights,
        ]);
        assert_eq!(
            swin.unwrap().pose_pretrained_file(),
            Some(Path::new(weights))
        );
        let alias = config(&["--imagenet-weights", weights]).unwrap();
        assert_eq!(alias.pretrained.as_deref(), Some(Path::new(weights)));
        let scratch = config(&["--encoder", "mpvit-tiny", "--from-scratch"]).unwrap();
        assert_eq!((scratch.pretrained, scratch.pose_pretrained), (None, None));
        let demo = ["--preset", "demo", "--split", split.as_str()];
        assert!(parse(&demo).train_config(dir.path(), false).is_ok());

        let err = config_error(
            dir.path(),
            &joined(&preset, &["--pretrained", "/nonexistent/r18.pth"]),
        );
        assert!(
            err.starts_with("--pretrained /nonexistent/r18.pth"),
            "{err}"
        );
        let conflict = [
            "coordinator",
            "--preset",
            "demo",
            "--from-scratch",
            "--pretrained",
            "w",
        ];
        let err = Args::try_parse_checked_from(conflict).unwrap_err();
        assert_eq!(err.kind(), clap::error::ErrorKind::ArgumentConflict);
        let err = Args::try_parse_checked_from(["coordinator", "--from-scratch"]).unwrap_err();
        assert_eq!(err.kind(), clap::error::ErrorKind::MissingRequiredArgument);
    }

    /// A checkpoint of `config` under `out` as the coordinator writes it (placeholder
    /// weights: the coordinator never reads them), and its folder.
    fn checkpoint_of(out: &Path, config: &TrainConfig) -> PathBuf {
        use sha2::Digest;
        let position = crate::checkpoint::Recorded {
            epoch: 0,
            step: None,
            global_step: 4,
            steps_per_epoch: 4,
            seed: 0,
            workers: 1,
            num_samples: 4,
            weights_hash: 1,
            protocol_version: proto::PROTOCOL_VERSION,
        };
        let weights = b"weights";
        let agreed = format!("{:x}", sha2::Sha256::digest(weights));
        let contents = crate::checkpoint::Contents {
            weights,
            agreed_sha256: &agreed,
            optimizer: b"opt",
            teacher: None,
            metrics: &records::EpochSummary::default(),
        };
        crate::checkpoint::write(out, config, &position, &contents).unwrap()
    }

    /// --load-weights takes a verified checkpoint of the run's networks in place of ImageNet
    /// weights; another architecture, a damaged checkpoint, a folder of neither kind or
    /// --pretrained beside it is refused, naming the flag.
    #[test]
    fn load_weights_takes_a_verified_checkpoint_of_the_runs_networks() {
        let (dir, split) = split_file();
        let earlier = TrainConfig::paper(dir.path().into(), split.clone().into());
        let folder = checkpoint_of(&dir.path().join("earlier"), &earlier);
        let folder_arg = folder.to_str().unwrap();
        let preset = ["--preset", "paper-640x192", "--split", &split];
        fn joined<'a>(a: &[&'a str], b: &[&'a str]) -> Vec<&'a str> {
            [a, b].concat()
        }
        let config = parse(&joined(&preset, &["--load-weights", folder_arg]))
            .train_config(dir.path(), false)
            .unwrap();
        assert_eq!(config.load_weights.as_deref(), Some(folder.as_path()));

        let refused = |args: &[&str]| {
            let err = parse(&joined(&preset, args)).train_config(dir.path(), false);
            format!("{:#}", err.unwrap_err())
        };
        let err = refused(&["--load-weights", folder_arg, "--decoder", "monodepth2"]);
        assert!(
            err.starts_with(&format!("--load-weights {folder_arg}")),
            "{err}"
        );
        assert!(
            err.contains("holds a resnet18 encoder, hr decoder"),
            "{err}"
        );
        assert!(
            err.contains("this run trains a resnet18 encoder, monodepth2"),
            "{err}"
        );
        let empty = dir.path().join("empty");
        std::fs::create_dir(&empty).unwrap();
        let err = refused(&["--load-weights", empty.to_str().unwrap()]);
        assert!(err.contains("holds neither a checkpoint"), "{err}");
        std::fs::write(folder.join("weights.safetensors"), b"other").unwrap();
        let err = refused(&["--load-weights", folder_arg]);
        assert!(err.contains("weights.safetensors does not match"), "{err}");

        let both = ["coordinator", "--load-weights", "a", "--pretrained", "b"];
        let err = Args::try_parse_checked_from(both).unwrap_err();
        assert_eq!(err.kind(), clap::error::ErrorKind::ArgumentConflict);
        let mut recorded = config;
        recorded.pretrained = Some(dir.path().join("train.txt"));
        let err = parse(&["--resume"]).resume_config(recorded).unwrap_err();
        assert!(format!("{err:#}").contains("drop --pretrained"), "{err:#}");
    }

    /// --teacher-weights records a verified checkpoint of the run's networks with its digest,
    /// needs distillation, and a run whose teacher changed since is refused.
    #[test]
    fn teacher_weights_record_a_frozen_teacher_and_refuse_it_once_changed() {
        let (dir, split) = split_file();
        let earlier = TrainConfig::paper(dir.path().into(), split.clone().into());
        let folder = checkpoint_of(&dir.path().join("earlier"), &earlier);
        let folder_arg = folder.to_str().unwrap();
        let preset = [
            "--preset",
            "paper-640x192",
            "--from-scratch",
            "--split",
            &split,
        ];
        let with =
            |args: &[&str]| parse(&[&preset[..], args].concat()).train_config(dir.path(), false);
        let config = with(&["--teacher-weights", folder_arg]).unwrap();
        let teacher = config
            .method
            .teacher_weights
            .clone()
            .expect("a frozen teacher");
        assert_eq!(teacher.folder, folder);
        let weights = std::fs::read(folder.join("weights.safetensors")).unwrap();
        use sha2::Digest;
        assert_eq!(
            teacher.sha256,
            format!("{:x}", sha2::Sha256::digest(&weights))
        );
        assert!(config.distillation_weight(0) > 0.0 && !config.teacher_from_last_epoch(1));
        let err = with(&["--teacher-weights", folder_arg, "--distillation", "off"]).unwrap_err();
        assert!(
            format!("{err:#}").contains("add --distillation on"),
            "{err:#}"
        );
        let err = with(&["--teacher-weights", folder_arg, "--decoder", "monodepth2"]).unwrap_err();
        let err = format!("{err:#}");
        assert!(
            err.contains("this run trains a resnet18 encoder, monodepth2"),
            "{err}"
        );

        // Monodepth2's model folder has no manifest: its files' digest tells a change.
        let monodepth2 = dir.path().join("monodepth2");
        std::fs::create_dir(&monodepth2).unwrap();
        for part in ["encoder", "depth", "pose_encoder", "pose"] {
            std::fs::write(monodepth2.join(format!("{part}.pth")), part).unwrap();
        }
        let m2 = monodepth2.to_str().unwrap();
        let baseline = [
            "--method",
            "baseline",
            "--split",
            &split,
            "--distillation",
            "on",
        ];
        let args = [&baseline[..], &["--teacher-weights", m2]].concat();
        let config = parse(&args).train_config(dir.path(), false).unwrap();
        let resumed = parse(&["--resume"]).resume_config(config.clone()).unwrap();
        assert_eq!(
            resumed.method.teacher_weights,
            config.method.teacher_weights
        );
        std::fs::write(monodepth2.join("depth.pth"), "retrained").unwrap();
        let err = parse(&["--resume"]).resume_config(config).unwrap_err();
        let err = format!("{err:#}");
        assert!(err.starts_with(&format!("--teacher-weights {m2}")), "{err}");
        assert!(err.contains("changed since the run began"), "{err}");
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
        let err =
            Args::try_parse_checked_from(["coordinator", "--config", file, "--method", "baseline"])
                .unwrap_err();
        assert_eq!(err.kind(), clap::error::ErrorKind::ArgumentConflict);
    }
}
