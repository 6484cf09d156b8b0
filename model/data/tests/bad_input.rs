//! Broken datasets: every error names the file (and line) at fault.

mod common;

use std::path::{Path, PathBuf};
use std::sync::Arc;

use common::*;
use data::calib::IntrinsicsSource;
use data::image_io::{ImageFormat, read_rgb, write_rgb};
use data::kitti::KittiRaw;
use data::loader::{DatasetOptions, EpochLoader, LoaderConfig, TripletDataset};
use data::synth::drive_folder;

/// A one-drive KITTI tree holding frames 0..3 of the shared dataset's first drive (left
/// camera), for tests that break files.
fn mini_tree(name: &str) -> (PathBuf, PathBuf) {
    let root = scratch(name);
    let src = KittiRaw::new(dataset());
    let dst = KittiRaw::new(&root);
    let folder = drive_folder("2011_09_26", 1);
    for frame in 0..4 {
        let from = src.image_path(&folder, frame, data::kitti::Side::Left, "png");
        let to = dst.image_path(&folder, frame, data::kitti::Side::Left, "png");
        std::fs::create_dir_all(to.parent().unwrap()).unwrap();
        std::fs::copy(from, to).unwrap();
    }
    for calib in ["calib_cam_to_cam.txt", "calib_velo_to_cam.txt"] {
        std::fs::copy(
            dataset().join("2011_09_26").join(calib),
            root.join("2011_09_26").join(calib),
        )
        .unwrap();
    }
    let split = root.join("split.txt");
    std::fs::write(&split, format!("{folder} 1 l\n{folder} 2 l\n")).unwrap();
    (root, split)
}

fn frame_path(root: &Path, frame: u32, ext: &str) -> PathBuf {
    KittiRaw::new(root).image_path(
        &drive_folder("2011_09_26", 1),
        frame,
        data::kitti::Side::Left,
        ext,
    )
}

/// The error the loader reports for the mini tree's first batch.
fn first_batch_error(root: &Path, split: &Path, skip_bad: bool) -> (Option<String>, usize, usize) {
    let data = open(split, root, DatasetOptions::default());
    let config = LoaderConfig {
        batch_size: 2,
        augment: false,
        skip_bad,
        ..loader_config()
    };
    let mut loader = EpochLoader::new(data, config, 0).unwrap();
    match loader.next().unwrap() {
        Ok(batch) => (None, batch.len(), loader.skipped_bad()),
        Err(e) => (Some(e.to_string()), 0, 0),
    }
}

#[test]
fn missing_frames_name_the_line_and_files() {
    let (root, split) = mini_tree("missing");
    let folder = drive_folder("2011_09_26", 1);
    // Line 3 needs frame 4, which does not exist; frame 0 has no predecessor.
    std::fs::write(
        &split,
        format!("{folder} 1 l\n\n{folder} 3 l\n{folder} 0 l\n"),
    )
    .unwrap();
    let err = TripletDataset::open(&root, &split, DatasetOptions::default())
        .unwrap_err()
        .to_string();
    assert!(err.contains(&format!("{}:3:", split.display())), "{err}");
    assert!(
        err.contains(&frame_path(&root, 4, "jpg").display().to_string()),
        "{err}"
    );
    assert!(err.contains("--skip-missing"), "{err}");
    let skipping = DatasetOptions {
        skip_missing: true,
        ..DatasetOptions::default()
    };
    let data = TripletDataset::open(&root, &split, skipping).unwrap();
    assert_eq!((data.len(), data.skipped_missing), (1, 2));
}

#[test]
fn corrupt_jpeg_names_the_file() {
    let (root, split) = mini_tree("corrupt-jpeg");
    let png = frame_path(&root, 2, "png");
    let image = read_rgb(&png).unwrap();
    std::fs::remove_file(&png).unwrap();
    let jpg = frame_path(&root, 2, "jpg");
    write_rgb(&jpg, &image, ImageFormat::Jpeg).unwrap();
    let good = std::fs::read(&jpg).unwrap();
    // A damaged file (JPEG magic, then garbage) and a truncated one.
    let mut garbage = good[..2].to_vec();
    garbage.extend((0..4000u32).map(|i| (i.wrapping_mul(2_654_435_761) >> 13) as u8));
    for broken in [garbage, good[..good.len() / 2].to_vec()] {
        std::fs::write(&jpg, &broken).unwrap();
        let (err, _, _) = first_batch_error(&root, &split, false);
        let err = err.expect("a broken JPEG is an error");
        assert!(err.contains(&jpg.display().to_string()), "{err}");
        assert!(err.contains("cannot decode"), "{err}");
        // With skip_bad both samples use frame 2, so both are dropped and counted.
        let (err, len, skipped) = first_batch_error(&root, &split, true);
        assert_eq!((err, len, skipped), (None, 0, 2));
    }
}

#[test]
fn truncated_png_names_the_file() {
    let (root, split) = mini_tree("truncated-png");
    let png = frame_path(&root, 3, "png");
    let bytes = std::fs::read(&png).unwrap();
    std::fs::write(&png, &bytes[..bytes.len() * 3 / 5]).unwrap();
    let (err, _, _) = first_batch_error(&root, &split, false);
    let err = err.expect("a truncated PNG is an error");
    assert!(err.contains(&png.display().to_string()), "{err}");
    // Only the triplet around frame 2 uses frame 3: one sample survives, intact.
    assert_eq!(first_batch_error(&root, &split, true), (None, 1, 1));
    let data = open(&split, &root, DatasetOptions::default());
    let config = LoaderConfig {
        batch_size: 2,
        augment: false,
        skip_bad: true,
        ..loader_config()
    };
    let batch = EpochLoader::new(Arc::clone(&data), config.clone(), 0)
        .unwrap()
        .next()
        .unwrap()
        .unwrap();
    let alone = data.load_sample(0, &config, 0).unwrap();
    assert_eq!(batch.indices, vec![0]);
    assert_eq!(
        (&batch.images, &batch.scaled, &batch.k),
        (&alone.images, &alone.scaled, &alone.k)
    );
}

#[test]
fn wrong_image_size_names_the_file() {
    let (root, split) = mini_tree("wrong-size");
    let png = frame_path(&root, 0, "png");
    let small = image::imageops::resize(
        &read_rgb(&png).unwrap(),
        WIDTH / 2,
        HEIGHT,
        image::imageops::FilterType::Triangle,
    );
    write_rgb(&png, &small, ImageFormat::Png).unwrap();
    let (err, _, _) = first_batch_error(&root, &split, false);
    let err = err.expect("frames of different sizes are an error");
    assert!(err.contains(&png.display().to_string()), "{err}");
    assert!(
        err.contains(&format!("{}x{}", WIDTH / 2, HEIGHT))
            && err.contains(&format!("{WIDTH}x{HEIGHT}")),
        "{err}"
    );
}

#[test]
fn malformed_calibration_names_the_file_and_line() {
    let (root, split) = mini_tree("bad-calib");
    let calib = root.join("2011_09_26/calib_cam_to_cam.txt");
    let text = std::fs::read_to_string(&calib).unwrap();
    let broken: Vec<String> = text
        .lines()
        .map(|l| {
            if l.starts_with("P_rect_02:") {
                "P_rect_02: 1.0 2.0 x".to_string()
            } else {
                l.to_string()
            }
        })
        .collect();
    let line = broken
        .iter()
        .position(|l| l.starts_with("P_rect_02:"))
        .unwrap()
        + 1;
    std::fs::write(&calib, broken.join("\n")).unwrap();
    let options = DatasetOptions {
        intrinsics: IntrinsicsSource::Calibration,
        ..DatasetOptions::default()
    };
    let err = TripletDataset::open(&root, &split, options)
        .unwrap_err()
        .to_string();
    assert!(
        err.contains(&format!("{}:{line}", calib.display())),
        "{err}"
    );
    assert!(err.contains("`x` is not a number"), "{err}");
    let skipping = DatasetOptions {
        skip_bad: true,
        ..options
    };
    let data = TripletDataset::open(&root, &split, skipping).unwrap();
    assert_eq!((data.len(), data.skipped_bad_calib), (0, 2));
    // The fixed-K default never reads the calibration.
    assert_eq!(
        TripletDataset::open(&root, &split, DatasetOptions::default())
            .unwrap()
            .len(),
        2
    );
}
