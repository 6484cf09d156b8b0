//! `monodist`: synthetic KITTI data, ground-truth export, prediction, evaluation and loader
//! benchmarks; one module a subcommand.

// The flags' doc comments are their `--help`, where `<stem>` and `<split>` are meant as
// written, not as HTML.
#![allow(rustdoc::invalid_html_tags)]

mod bench_loader;
mod depth_pictures;
mod eval_split;
mod evaluate;
mod export_gt;
mod gt_file;
mod inference;
mod prediction;
mod synth;

use anyhow::Result;
use clap::{Parser, Subcommand};
use indicatif::{ProgressBar, ProgressStyle};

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
    Synth(synth::SynthArgs),
    /// Export ground-truth depth for a split's lines (Monodepth2's export_gt_depth.py).
    ExportGt(export_gt::ExportGtArgs),
    /// Evaluate predicted disparities, from a file or a trained network, against ground truth
    /// (Monodepth2's evaluate_depth.py).
    Evaluate(evaluate::EvaluateArgs),
    /// Predict disparities with a trained depth network: for a split's lines, saved as one
    /// N x H x W `.npy` (Monodepth2's --save_pred_disps), or for any images, as a depth
    /// picture and a `.npy` each (Monodepth2's test_simple.py).
    Predict(prediction::PredictArgs),
    /// Measure the training loader's throughput in triplets per second.
    BenchLoader(bench_loader::BenchLoaderArgs),
}

fn main() -> Result<()> {
    match Cli::parse().command {
        Command::Synth(args) => synth::run(args),
        Command::ExportGt(args) => export_gt::run(args),
        Command::Evaluate(args) => evaluate::run(args),
        Command::Predict(args) => prediction::run(args),
        Command::BenchLoader(args) => bench_loader::run(args),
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
