//! `monodist-bench`: time warm training steps of the real model on random batches.
//!
//! Prints one table row per run: backend, card, resolution, batch, method, encoder, decoder,
//! parameters (both networks, millions), ms/step, the host's part of it (until the step's last
//! operation is queued), images/s,
//! the device memory the backend's pool holds afterwards and the time to the first step
//! (kernel compilation and autotuning on GPUs; run twice with the same `--kernel-cache` to see
//! the warm figure).

use anyhow::Result;
use clap::Parser;
use config::{BackendKind, Decoder, Encoder, Method, Precision, TrainConfig, Variant};
use model::backend::{
    BackendTask, GpuRuntimeOptions, check_device, device_report, parse_compiled, run_on,
};
use model::bench::{StepTiming, profile_phases, time_steps};
use model::nets::Monodepth;

#[derive(Parser, Debug)]
#[command(version, about)]
struct Args {
    /// cpu, cuda or wgpu (those compiled into this binary).
    #[arg(long, default_value = "cpu", value_parser = parse_compiled)]
    backend: BackendKind,
    /// Device index for GPU backends.
    #[arg(long, default_value_t = 0)]
    device: usize,
    /// Resolutions to time, as WIDTHxHEIGHT.
    #[arg(long, value_delimiter = ',', default_value = "640x192")]
    size: Vec<String>,
    /// Per-step batch, one per size (or one for all).
    #[arg(long, value_delimiter = ',', default_value = "12")]
    batch: Vec<usize>,
    /// `baseline` (Monodepth2), `paper` (distillation + multiview check + offset refinement),
    /// comma-separated.
    #[arg(long, value_enum, value_delimiter = ',', default_value = "baseline")]
    method: Vec<Method>,
    /// Each method's step under these variants, comma-separated: `paper` (the rule as the
    /// paper writes it), `authors` (the SRD authors' code).
    #[arg(long, value_enum, value_delimiter = ',', default_value = "paper")]
    variant: Vec<Variant>,
    /// The number format of the teacher's forward passes (`paper`) [default: f32].
    #[arg(long, value_enum)]
    teacher_precision: Option<Precision>,
    /// The depth encoder (default: the method's, ResNet18).
    #[arg(long, value_enum)]
    encoder: Option<Encoder>,
    /// The depth decoder (default: the method's: `baseline` Monodepth2's, `paper` HR's).
    #[arg(long, value_enum)]
    decoder: Option<Decoder>,
    #[arg(long, default_value_t = 3)]
    warmup: usize,
    #[arg(long, default_value_t = 20)]
    steps: usize,
    #[command(flatten)]
    gpu: GpuRuntimeOptions,
    /// Also print where a step's time goes, phase by phase (the teacher's phases with `paper`).
    #[arg(long)]
    profile: bool,
}

fn parse_size(s: &str) -> Result<(usize, usize)> {
    let (w, h) = s
        .split_once('x')
        .ok_or_else(|| anyhow::anyhow!("size `{s}`: expected WIDTHxHEIGHT, e.g. 640x192"))?;
    Ok((w.parse()?, h.parse()?))
}

/// One benchmark run: warm step time, then (`--profile`) the phase split.
struct Bench<'a> {
    config: &'a TrainConfig,
    args: &'a Args,
}

impl BackendTask for Bench<'_> {
    /// The timing and the networks' trainable parameters (depth and pose).
    type Output = Result<(StepTiming, usize)>;
    fn run<B: burn::tensor::backend::AutodiffBackend>(self, device: B::Device) -> Self::Output {
        let (config, args) = (self.config, self.args);
        let params =
            burn::module::Module::num_params(&Monodepth::<B>::init(&config.model, &device));
        // Each step's time as it ends, so that a run cut short still tells how far it got.
        let timing = time_steps::<B>(config, &device, args.warmup, args.steps, |step, time| {
            eprintln!("    step {step}: {:.1} ms", time.as_secs_f64() * 1e3)
        })?;
        eprintln!("    first step's loss: {:?}", timing.first_loss);
        if args.profile {
            for time in profile_phases::<B>(config, &device, args.steps.min(5))? {
                let ms = |t: std::time::Duration| t.as_secs_f64() * 1e3;
                eprintln!(
                    "    {:>18}: {:8.2} ms (host {:.2} ms)",
                    time.phase,
                    ms(time.wall),
                    ms(time.host)
                );
            }
        }
        Ok((timing, params))
    }
}

/// A choice as its flag spells it (`mpvit-tiny`).
fn choice_name(choice: impl clap::ValueEnum) -> String {
    let value = choice.to_possible_value().expect("no choice is hidden");
    value.get_name().to_string()
}

fn main() -> Result<()> {
    let args = Args::parse();
    if !args.gpu.apply()? && args.gpu.any() {
        eprintln!("note: the GPU runtime options are ignored: no GPU backend in this build");
    }
    check_device(args.backend, args.device)?;
    if let (BackendKind::Cuda, Some(line)) = (args.backend, args.gpu.describe_convolutions()) {
        eprintln!("{line}");
    }
    // The pool keeps most of what earlier rows allocated, so the memory column of a later row
    // includes theirs: run one size and method per invocation for memory figures.
    println!(
        "| backend | card | resolution | batch | method | encoder | decoder | params (M) | ms/step | host ms/step | images/s | pool memory (GiB) | first step (s) |"
    );
    println!("|---|---|---|---|---|---|---|---|---|---|---|---|---|");
    for (i, size) in args.size.iter().enumerate() {
        let (width, height) = parse_size(size)?;
        let batch = *args
            .batch
            .get(i)
            .or(args.batch.last())
            .expect("a batch size");
        let runs = args
            .method
            .iter()
            .flat_map(|&m| args.variant.iter().map(move |&v| (m, v)));
        for (method, variant) in runs {
            let mut config = method.config("-".into(), "-".into());
            config.method.set_variant(variant);
            config.method.teacher_precision = args.teacher_precision;
            let method = match variant {
                Variant::Paper => choice_name(method),
                Variant::Authors => format!("{} (authors)", choice_name(method)),
            };
            config.width = width;
            config.height = height;
            config.batch_size = batch;
            if let Some(encoder) = args.encoder {
                config.model.set_encoder(encoder);
            }
            if let Some(decoder) = args.decoder {
                config.model.decoder = decoder;
            }
            config.model.check(height, width)?;
            let (timing, params) = run_on(
                args.backend,
                args.device,
                Bench {
                    config: &config,
                    args: &args,
                },
            )??;
            let ms = timing.per_step.as_secs_f64() * 1e3;
            let device = device_report(args.backend, args.device);
            let memory = device.memory_reserved.map_or("-".to_string(), |bytes| {
                format!("{:.2}", bytes as f64 / (1u64 << 30) as f64)
            });
            println!(
                "| {} | {} | {width}x{height} | {batch} | {method} | {} | {} | {:.2} | {ms:.1} | {:.1} | {:.1} | {memory} | {:.1} |",
                args.backend,
                device.name,
                config.model.encoder.map_or_else(
                    || format!("resnet{}", config.model.depth_layers),
                    choice_name
                ),
                choice_name(config.model.decoder),
                params as f64 / 1e6,
                timing.host_per_step.as_secs_f64() * 1e3,
                batch as f64 / timing.per_step.as_secs_f64(),
                timing.first_step.as_secs_f64()
            );
        }
    }
    if let (BackendKind::Cuda, Some(line)) = (args.backend, model::backend::convolution_counts()) {
        eprintln!("{line}");
    }
    Ok(())
}
