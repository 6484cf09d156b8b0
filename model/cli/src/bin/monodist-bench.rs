//! `monodist-bench`: time warm training steps of the real model on random batches, or count
//! its networks (`--count`).
//!
//! Prints one table row per run: backend, card, resolution, batch, method, encoder, decoder,
//! parameters (both networks, millions), ms/step, the host's part of it (until the step's last
//! operation is queued), images/s,
//! the device memory the backend's pool holds afterwards and the time to the first step
//! (kernel compilation and autotuning on GPUs; run twice with the same `--kernel-cache` to see
//! the warm figure).
//!
//! `--count` times nothing: per configuration, the networks' parameters and the
//! multiply-accumulates of a forward pass (`model::count`), as a table or (`--format json`)
//! a JSON array, the paper's Table III columns.

use anyhow::Result;
use clap::Parser;
use config::{BackendKind, Decoder, Encoder, Method, Precision, TrainConfig, Variant};
use model::backend::{
    BackendTask, GpuRuntimeOptions, check_device, device_report, parse_compiled, run_on,
};
use model::bench::{StepTiming, profile_phases, time_steps};
use model::count::{NetworkCount, count_networks};
use model::nets::Monodepth;
use serde::Serialize;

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
    /// The depth encoders, comma-separated (default: the method's, ResNet18).
    #[arg(long, value_enum, value_delimiter = ',')]
    encoder: Vec<Encoder>,
    /// The depth decoders, comma-separated (default: the method's: `baseline` Monodepth2's,
    /// `paper` HR's).
    #[arg(long, value_enum, value_delimiter = ',')]
    decoder: Vec<Decoder>,
    #[arg(long, default_value_t = 3)]
    warmup: usize,
    #[arg(long, default_value_t = 20)]
    steps: usize,
    #[command(flatten)]
    gpu: GpuRuntimeOptions,
    /// Also print where a step's time goes, phase by phase (the teacher's phases with `paper`).
    #[arg(long)]
    profile: bool,
    /// Time nothing: count each configuration's parameters and the multiply-accumulates of
    /// one forward pass of its depth network(s) (convolutions, linear layers, matrix products;
    /// on the CPU, whatever --backend says).
    #[arg(long)]
    count: bool,
    /// How --count prints: a Markdown table, or a JSON array of one object per configuration.
    #[arg(long, value_enum, default_value = "table", requires = "count")]
    format: Format,
}

#[derive(Clone, Copy, Debug, clap::ValueEnum)]
enum Format {
    Table,
    Json,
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

/// One configuration to time or count: the training configuration and its names in a row.
struct Configuration {
    config: TrainConfig,
    method: String,
    encoder: String,
    decoder: String,
}

/// Every configuration the flags ask for: sizes (with their batches) x methods x variants x
/// encoders x decoders, each checked against its size.
fn configurations(args: &Args) -> Result<Vec<Configuration>> {
    let mut out = Vec::new();
    for (i, size) in args.size.iter().enumerate() {
        let (width, height) = parse_size(size)?;
        let batch = *args
            .batch
            .get(i)
            .or(args.batch.last())
            .expect("a batch size");
        for &method in &args.method {
            for &variant in &args.variant {
                for &encoder in &or_default(&args.encoder) {
                    for &decoder in &or_default(&args.decoder) {
                        let mut config = method.config("-".into(), "-".into());
                        config.method.set_variant(variant);
                        config.method.teacher_precision = args.teacher_precision;
                        (config.width, config.height, config.batch_size) = (width, height, batch);
                        if let Some(encoder) = encoder {
                            config.model.set_encoder(encoder);
                        }
                        if let Some(decoder) = decoder {
                            config.model.decoder = decoder;
                        }
                        config.model.check(height, width)?;
                        out.push(Configuration {
                            method: match variant {
                                Variant::Paper => choice_name(method),
                                Variant::Authors => format!("{} (authors)", choice_name(method)),
                            },
                            encoder: config.model.encoder.map_or_else(
                                || format!("resnet{}", config.model.depth_layers),
                                choice_name,
                            ),
                            decoder: choice_name(config.model.decoder),
                            config,
                        });
                    }
                }
            }
        }
    }
    Ok(out)
}

/// Each choice given, or the method's own (`None`) when none is.
fn or_default<T: Copy>(choices: &[T]) -> Vec<Option<T>> {
    match choices {
        [] => vec![None],
        _ => choices.iter().copied().map(Some).collect(),
    }
}

/// A configuration's `--count` row: Table III's parameters and multiply-accumulates.
#[derive(Serialize)]
struct CountRow<'a> {
    encoder: &'a str,
    decoder: &'a str,
    size: String,
    method: &'a str,
    /// What the method trains and runs: depth and pose networks, and the teacher's copy of the
    /// depth network when it distils (the paper counts the teacher).
    params: usize,
    /// One forward pass of each depth network: the student's, and the teacher's when it
    /// distils.
    macs: u64,
    teacher_params: usize,
    #[serde(flatten)]
    networks: NetworkCount,
}

impl<'a> CountRow<'a> {
    fn new(run: &'a Configuration) -> Self {
        let config = &run.config;
        let networks = count_networks(&config.model, config.height, config.width);
        let teachers = usize::from(config.method.distillation);
        CountRow {
            encoder: &run.encoder,
            decoder: &run.decoder,
            size: format!("{}x{}", config.width, config.height),
            method: &run.method,
            params: networks.depth_params * (1 + teachers) + networks.pose_params,
            macs: networks.depth_macs.total() * (1 + teachers as u64),
            teacher_params: networks.depth_params * teachers,
            networks,
        }
    }
}

fn print_counts(runs: &[Configuration], format: Format) -> Result<()> {
    let rows = runs.iter().map(CountRow::new);
    match format {
        Format::Json => println!(
            "{}",
            serde_json::to_string_pretty(&rows.collect::<Vec<_>>())?
        ),
        Format::Table => {
            println!(
                "| resolution | method | encoder | decoder | params (M) | depth params (M) | GMACs | depth GMACs | pose GMACs |"
            );
            println!("|---|---|---|---|---|---|---|---|---|");
            let (m, g) = (|n: usize| n as f64 / 1e6, |n: u64| n as f64 / 1e9);
            for row in rows {
                println!(
                    "| {} | {} | {} | {} | {:.2} | {:.2} | {:.2} | {:.2} | {:.2} |",
                    row.size,
                    row.method,
                    row.encoder,
                    row.decoder,
                    m(row.params),
                    m(row.networks.depth_params),
                    g(row.macs),
                    g(row.networks.depth_macs.total()),
                    g(row.networks.pose_macs.total())
                );
            }
        }
    }
    Ok(())
}

fn main() -> Result<()> {
    let args = Args::parse();
    let runs = configurations(&args)?;
    if args.count {
        return print_counts(&runs, args.format);
    }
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
    for run in &runs {
        let config = &run.config;
        let (timing, params) = run_on(
            args.backend,
            args.device,
            Bench {
                config,
                args: &args,
            },
        )??;
        let ms = timing.per_step.as_secs_f64() * 1e3;
        let device = device_report(args.backend, args.device);
        let memory = device.memory_reserved.map_or("-".to_string(), |bytes| {
            format!("{:.2}", bytes as f64 / (1u64 << 30) as f64)
        });
        println!(
            "| {} | {} | {}x{} | {} | {} | {} | {} | {:.2} | {ms:.1} | {:.1} | {:.1} | {memory} | {:.1} |",
            args.backend,
            device.name,
            config.width,
            config.height,
            config.batch_size,
            run.method,
            run.encoder,
            run.decoder,
            params as f64 / 1e6,
            timing.host_per_step.as_secs_f64() * 1e3,
            config.batch_size as f64 / timing.per_step.as_secs_f64(),
            timing.first_step.as_secs_f64()
        );
    }
    if let (BackendKind::Cuda, Some(line)) = (args.backend, model::backend::convolution_counts()) {
        eprintln!("{line}");
    }
    Ok(())
}
