//! `synth`: the KITTI raw layout it writes, its splits and its calibration.

mod common;

use std::path::Path;

use common::*;
use data::calib::IntrinsicsSource;
use data::gt::read_depth_png;
use data::image_io::read_rgb;
use data::kitti::{KittiRaw, read_split};
use data::loader::{DatasetOptions, LoaderConfig};
use data::synth::{drive_folder, generate};

#[test]
fn synth_writes_kitti_layout_and_valid_splits() {
    let root = dataset();
    let raw = KittiRaw::new(root);
    let folder = drive_folder("2011_09_26", 1);
    for side in ['l', 'r'] {
        let side = if side == 'l' {
            data::kitti::Side::Left
        } else {
            data::kitti::Side::Right
        };
        let image = read_rgb(&raw.image_path(&folder, 0, side, "png")).unwrap();
        assert_eq!(image.dimensions(), (WIDTH, HEIGHT));
        let depth = read_depth_png(&raw.improved_depth_path(&folder, 0, side)).unwrap();
        assert!(depth.data.iter().filter(|&&d| d > 0.0).count() > depth.data.len() / 2);
    }
    assert!(raw.velodyne_path(&folder, 5).is_file());
    let mut total = 0;
    for name in ["train", "val", "test"] {
        let entries = read_split(&split(name)).unwrap();
        total += entries.len();
        for e in &entries {
            assert!(
                (1..5).contains(&e.frame),
                "{name}: frame {} is a drive's first or last",
                e.frame
            );
        }
        if name == "test" {
            assert!(!entries.is_empty());
            assert!(entries.iter().all(|e| e.side == data::kitti::Side::Left));
        }
    }
    assert_eq!(total, 2 * 4, "every interior frame is in exactly one split");
    // Deterministic by seed: the same seed renders the same bytes.
    let again = scratch("synth-again");
    let mut one_drive = synth_config(11);
    one_drive.drives = 1;
    generate(&again, &one_drive, &|| {}).unwrap();
    let path = |r: &Path| KittiRaw::new(r).image_path(&folder, 3, data::kitti::Side::Right, "png");
    assert_eq!(
        std::fs::read(path(root)).unwrap(),
        std::fs::read(path(&again)).unwrap()
    );
    // Rendered texture is rich: neighbouring pixels differ.
    let image = read_rgb(&path(root)).unwrap();
    let distinct: std::collections::HashSet<_> = image.pixels().map(|p| p.0).collect();
    assert!(distinct.len() > 500, "{} distinct colours", distinct.len());
}

#[test]
fn calibration_intrinsics_match_the_renderer() {
    let data = open(
        &split("train"),
        dataset(),
        DatasetOptions {
            intrinsics: IntrinsicsSource::Calibration,
            ..DatasetOptions::default()
        },
    );
    let sample = data
        .load_sample(
            0,
            &LoaderConfig {
                augment: false,
                ..loader_config()
            },
            0,
        )
        .unwrap();
    // KITTI's fx = 721.5377 at 1242 px wide, scaled to the loader's 96 px.
    let fx = 721.5377 * f64::from(WIDTH) / 1242.0 / f64::from(WIDTH) * 96.0;
    assert!(
        (f64::from(sample.k[0]) - fx).abs() < 1e-3,
        "{}",
        sample.k[0]
    );
}
