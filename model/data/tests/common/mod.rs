//! The shared fixture of the data, evaluation and `monodist` tests: one small synthetic
//! KITTI-format dataset, made once per test binary, and a scratch folder per test.
#![allow(dead_code)] // each test binary uses its own part of it

use std::path::{Path, PathBuf};
use std::sync::{Arc, OnceLock};

use data::loader::{Batch, DatasetOptions, EpochLoader, LoaderConfig, TripletDataset};
use data::synth::{LidarModel, SynthConfig, generate};

pub const WIDTH: u32 = 192;
pub const HEIGHT: u32 = 64;

pub fn scratch(name: &str) -> PathBuf {
    let dir = Path::new(env!("CARGO_TARGET_TMPDIR")).join(name);
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

pub fn synth_config(seed: u64) -> SynthConfig {
    SynthConfig {
        seed,
        drives: 2,
        frames: 6,
        width: WIDTH,
        height: HEIGHT,
        lidar: LidarModel {
            azimuth_steps: 800,
            ..LidarModel::default()
        },
        ..SynthConfig::default()
    }
}

/// One shared synthetic dataset (2 drives x 6 frames at 192 x 64), made once per test run.
pub fn dataset() -> &'static Path {
    static ROOT: OnceLock<PathBuf> = OnceLock::new();
    ROOT.get_or_init(|| {
        let root = scratch("synth-shared");
        generate(&root, &synth_config(11), &|| {}).unwrap();
        root
    })
}

pub fn split(name: &str) -> PathBuf {
    dataset()
        .join("splits/synth")
        .join(format!("{name}_files.txt"))
}

pub fn loader_config() -> LoaderConfig {
    LoaderConfig {
        height: 32,
        width: 96,
        batch_size: 2,
        prefetch: 2,
        seed: 5,
        ..LoaderConfig::default()
    }
}

pub fn open(split_file: &Path, root: &Path, options: DatasetOptions) -> Arc<TripletDataset> {
    Arc::new(TripletDataset::open(root, split_file, options).unwrap())
}

pub fn collect_epoch(
    dataset: &Arc<TripletDataset>,
    config: &LoaderConfig,
    epoch: u64,
) -> Vec<Batch> {
    EpochLoader::new(Arc::clone(dataset), config.clone(), epoch)
        .unwrap()
        .map(|b| b.unwrap())
        .collect()
}
