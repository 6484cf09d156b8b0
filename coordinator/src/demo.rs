//! The embedded default: a small synthetic KITTI-layout dataset, made once in a cache folder.

use std::path::PathBuf;

use anyhow::{Context, Result};
use data::synth::{SynthConfig, generate};
use indicatif::{ProgressBar, ProgressStyle};

/// Bump when the dataset below changes, so stale caches are not reused.
const NAME: &str = "synth-demo-v1";

fn cache_root() -> PathBuf {
    if let Some(dir) = std::env::var_os("MONODIST_CACHE") {
        return PathBuf::from(dir);
    }
    if let Some(dir) = std::env::var_os("XDG_CACHE_HOME") {
        return PathBuf::from(dir).join("monodist");
    }
    match std::env::var_os("HOME") {
        Some(home) => PathBuf::from(home).join(".cache").join("monodist"),
        None => std::env::temp_dir().join("monodist-cache"),
    }
}

fn config() -> SynthConfig {
    SynthConfig {
        seed: 1,
        drives: 2,
        frames: 24,
        width: 128,
        height: 64,
        ..SynthConfig::default()
    }
}

/// The demo dataset's root (`$MONODIST_CACHE`, else `$XDG_CACHE_HOME/monodist`, else
/// `~/.cache/monodist`), generated on first use.
pub fn dataset() -> Result<PathBuf> {
    let root = cache_root().join(NAME);
    if root.join("splits/synth/train_files.txt").is_file() {
        return Ok(root);
    }
    let config = config();
    let partial = root.with_extension("partial");
    if partial.exists() {
        std::fs::remove_dir_all(&partial)
            .with_context(|| format!("removing {}", partial.display()))?;
    }
    let bar = ProgressBar::new(u64::from(config.drives * config.frames));
    bar.set_style(
        ProgressStyle::with_template(
            "{spinner} rendering the demo dataset {bar:30} {pos}/{len} frames",
        )
        .expect("valid template"),
    );
    let summary = generate(&partial, &config, &|| bar.inc(1))
        .with_context(|| format!("generating the demo dataset in {}", partial.display()))?;
    bar.finish_and_clear();
    std::fs::rename(&partial, &root).with_context(|| format!("moving it to {}", root.display()))?;
    tracing::info!(
        "demo dataset: {} training triplets in {}",
        summary.train,
        root.display()
    );
    Ok(root)
}
