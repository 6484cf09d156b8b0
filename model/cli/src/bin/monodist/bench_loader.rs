//! `monodist bench-loader`: the training loader's throughput.

use std::path::PathBuf;
use std::sync::Arc;
use std::time::Instant;

use anyhow::{Context, Result, bail};
use clap::Args;

use data::calib::IntrinsicsSource;
use data::loader::{DatasetOptions, EpochLoader, LoaderConfig, TripletDataset};

use crate::progress_bar;

#[derive(Args)]
pub struct BenchLoaderArgs {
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

pub fn run(args: BenchLoaderArgs) -> Result<()> {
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
