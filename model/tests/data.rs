//! The data pipeline and evaluation, end to end on small synthetic datasets made by `synth`.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::{Arc, OnceLock};

use model::data::calib::IntrinsicsSource;
use model::data::gt::{
    GroundTruthSource, VelodyneDepth, export_ground_truth, read_depth_png, read_ground_truth,
    write_ground_truth,
};
use model::data::image_io::{ImageFormat, read_rgb, write_rgb};
use model::data::kitti::{KittiRaw, SplitEntry, read_split};
use model::data::loader::{DatasetOptions, EpochLoader, LoaderConfig, TripletDataset, shard};
use model::data::npy::{Array, write_npy};
use model::data::synth::{LidarModel, SynthConfig, drive_folder, generate};
use model::eval::predict::{MAX_DEPTH, MIN_DEPTH, load_input};
use model::eval::{KittiProtocol, Scaling, disp_to_depth, evaluate_kitti, post_process_disparity};

const WIDTH: u32 = 192;
const HEIGHT: u32 = 64;

fn scratch(name: &str) -> PathBuf {
    let dir = Path::new(env!("CARGO_TARGET_TMPDIR")).join(name);
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

fn synth_config(seed: u64) -> SynthConfig {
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
fn dataset() -> &'static Path {
    static ROOT: OnceLock<PathBuf> = OnceLock::new();
    ROOT.get_or_init(|| {
        let root = scratch("synth-shared");
        generate(&root, &synth_config(11), &|| {}).unwrap();
        root
    })
}

fn split(name: &str) -> PathBuf {
    dataset()
        .join("splits/synth")
        .join(format!("{name}_files.txt"))
}

fn loader_config() -> LoaderConfig {
    LoaderConfig {
        height: 32,
        width: 96,
        batch_size: 2,
        prefetch: 2,
        seed: 5,
        ..LoaderConfig::default()
    }
}

fn open(split_file: &Path, root: &Path, options: DatasetOptions) -> Arc<TripletDataset> {
    Arc::new(TripletDataset::open(root, split_file, options).unwrap())
}

fn collect_epoch(
    dataset: &Arc<TripletDataset>,
    config: &LoaderConfig,
    epoch: u64,
) -> Vec<model::data::loader::Batch> {
    EpochLoader::new(Arc::clone(dataset), config.clone(), epoch)
        .unwrap()
        .map(|b| b.unwrap())
        .collect()
}

#[test]
fn synth_writes_kitti_layout_and_valid_splits() {
    let root = dataset();
    let raw = KittiRaw::new(root);
    let folder = drive_folder("2011_09_26", 1);
    for side in ['l', 'r'] {
        let side = if side == 'l' {
            model::data::kitti::Side::Left
        } else {
            model::data::kitti::Side::Right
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
            assert!(
                entries
                    .iter()
                    .all(|e| e.side == model::data::kitti::Side::Left)
            );
        }
    }
    assert_eq!(total, 2 * 4, "every interior frame is in exactly one split");
    // Deterministic by seed: the same seed renders the same bytes.
    let again = scratch("synth-again");
    let mut one_drive = synth_config(11);
    one_drive.drives = 1;
    generate(&again, &one_drive, &|| {}).unwrap();
    let path =
        |r: &Path| KittiRaw::new(r).image_path(&folder, 3, model::data::kitti::Side::Right, "png");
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
fn velodyne_ground_truth_agrees_with_dense_depth() {
    let root = dataset();
    let entries = read_split(&split("test")).unwrap();
    let raw = KittiRaw::new(root);
    let source = GroundTruthSource::Velodyne(VelodyneDepth::CameraZ);
    let velodyne = export_ground_truth(&raw, &entries, source, &|| {}).unwrap();
    let mut checked = 0;
    let mut within = 0;
    let mut rel_errors = Vec::new();
    for (entry, gt) in entries.iter().zip(&velodyne) {
        let dense =
            read_depth_png(&raw.improved_depth_path(&entry.folder, entry.frame, entry.side))
                .unwrap();
        assert_eq!((gt.height, gt.width), (dense.height, dense.width));
        for y in 0..gt.height - 2 {
            for x in 0..gt.width - 2 {
                let d = gt.data[y * gt.width + x];
                if d <= 0.0 {
                    continue;
                }
                // Monodepth2 stores a point projecting to (u, v) at (round(u) - 1, round(v) - 1):
                // its true pixel is (x + 1, y + 1), within half a pixel. On a plane 1/z is affine
                // in the image, so the point's depth lies within the 3x3 neighbourhood's range.
                let at = |dx: usize, dy: usize| dense.data[(y + dy) * dense.width + x + dx];
                let neighbourhood: Vec<f32> = (0..3)
                    .flat_map(|dy| (0..3).map(move |dx| (dx, dy)))
                    .map(|(dx, dy)| at(dx, dy))
                    .collect();
                if neighbourhood.contains(&0.0) {
                    continue;
                }
                let lo = neighbourhood.iter().copied().fold(f32::INFINITY, f32::min);
                let hi = neighbourhood.iter().copied().fold(0.0, f32::max);
                checked += 1;
                // Slack: the PNG's 1/256 m quantisation.
                if d >= lo - 0.005 && d <= hi + 0.005 {
                    within += 1;
                }
                rel_errors.push(((d - at(1, 1)) / at(1, 1)).abs());
            }
        }
    }
    assert!(checked > 500, "only {checked} velodyne pixels");
    let share = within as f64 / checked as f64;
    // The rest are occlusion edges: the velodyne sits 27 cm behind the camera.
    assert!(
        share > 0.98,
        "{within} of {checked} velodyne depths match the dense depth"
    );
    rel_errors.sort_by(f32::total_cmp);
    let median = rel_errors[rel_errors.len() / 2];
    assert!(median < 0.01, "median relative difference {median}");
}

#[test]
fn perfect_predictions_score_zero_error() {
    let root = dataset();
    let raw = KittiRaw::new(root);
    let entries = read_split(&split("test")).unwrap();
    for (source, protocol) in [
        (
            GroundTruthSource::Velodyne(VelodyneDepth::Forward),
            KittiProtocol::Eigen,
        ),
        (GroundTruthSource::Improved, KittiProtocol::EigenBenchmark),
    ] {
        let mut gt = export_ground_truth(&raw, &entries, source, &|| {}).unwrap();
        // Predictions are clamped to 80 m, so only ground truth below that can be matched
        // exactly (the synthetic road reaches the horizon; KITTI's maps end near 80 m).
        for d in gt.iter_mut().flat_map(|g| g.data.iter_mut()) {
            if *d >= 80.0 {
                *d = 0.0;
            }
        }
        let (h, w) = (gt[0].height, gt[0].width);
        let disps: Vec<f32> = gt
            .iter()
            .flat_map(|g| g.data.iter().map(|&d| if d > 0.0 { 1.0 / d } else { 1.0 }))
            .collect();
        let lines: Vec<usize> = entries.iter().map(|e| e.line).collect();
        let report = evaluate_kitti(
            &gt,
            &Array::new(vec![gt.len(), h, w], disps),
            &lines,
            protocol,
            Scaling::default(),
        )
        .unwrap();
        assert!(report.metric("abs_rel").unwrap() < 1e-6, "{report:?}");
        assert!(report.metric("rmse").unwrap() < 1e-4, "{report:?}");
        assert_eq!(report.metric("a1"), Some(1.0));
        assert_eq!(report.images, entries.len());
    }
}

#[test]
fn loader_is_deterministic_and_shapes_are_as_documented() {
    let data = open(&split("train"), dataset(), DatasetOptions::default());
    let config = loader_config();
    let first = collect_epoch(&data, &config, 0);
    let second = collect_epoch(&data, &config, 0);
    assert_eq!(first.len(), data.len() / 2);
    for (a, b) in first.iter().zip(&second) {
        assert_eq!(a.indices, b.indices);
        assert_eq!(a.flipped, b.flipped);
        assert_eq!(a.images, b.images);
        assert_eq!(a.images_aug, b.images_aug);
        assert_eq!(a.identity_noise, b.identity_noise);
    }
    let batch = &first[0];
    assert_eq!(batch.identity_noise.len(), 2 * 2 * 32 * 96);
    let noise = &batch.identity_noise;
    let mean = noise.iter().sum::<f32>() / noise.len() as f32;
    let var = noise.iter().map(|v| (v - mean).powi(2)).sum::<f32>() / noise.len() as f32;
    assert!(
        mean.abs() < 0.05 && (var - 1.0).abs() < 0.05,
        "noise mean {mean}, variance {var}"
    );
    assert_eq!(batch.images_shape(), [2, 3, 3, 32, 96]);
    assert_eq!(batch.images.len(), 2 * 3 * 3 * 32 * 96);
    assert_eq!(batch.scaled.len(), 3);
    assert_eq!(batch.scaled[2].len(), 2 * 3 * 3 * 4 * 12);
    assert_eq!(batch.k.len(), 32);
    assert_eq!(batch.k[0], (0.58f64 * 96.0) as f32);
    assert!(batch.images.iter().all(|v| (0.0..=1.0).contains(v)));
    let other_epoch = collect_epoch(&data, &config, 1);
    let order = |batches: &[model::data::loader::Batch]| {
        batches
            .iter()
            .flat_map(|b| b.indices.clone())
            .collect::<Vec<_>>()
    };
    assert_ne!(order(&first), order(&other_epoch), "epochs reshuffle");
    // Augmentation draws both outcomes over a few epochs, and jitter changes only images_aug.
    let all: Vec<_> = (0..4)
        .flat_map(|e| collect_epoch(&data, &config, e))
        .collect();
    assert!(
        all.iter().any(|b| b.flipped.contains(&true))
            && all.iter().any(|b| b.flipped.contains(&false))
    );
    assert!(all.iter().any(|b| b.images != b.images_aug));
    // Un-augmented, the network input is the loss target.
    let plain = LoaderConfig {
        augment: false,
        ..config
    };
    assert!(
        collect_epoch(&data, &plain, 0)
            .iter()
            .all(|b| b.images == b.images_aug && !b.flipped.contains(&true))
    );
}

#[test]
fn flip_mirrors_the_images() {
    let data = open(&split("train"), dataset(), DatasetOptions::default());
    let config = LoaderConfig {
        augment: false,
        ..loader_config()
    };
    let plain = data.load_sample(0, &config, 0).unwrap();
    // Find an epoch whose draw flips sample 0 without jitter.
    let augmented = LoaderConfig {
        augment: true,
        ..config.clone()
    };
    let flipped = (0..64)
        .map(|epoch| data.load_sample(0, &augmented, epoch).unwrap())
        .find(|s| s.flipped[0])
        .expect("a flip in 64 draws");
    let (h, w) = (config.height, config.width);
    for plane in 0..9 {
        for y in 0..h {
            for x in 0..w {
                let a = plain.images[plane * h * w + y * w + x];
                let b = flipped.images[plane * h * w + y * w + (w - 1 - x)];
                assert!(
                    (a - b).abs() < 1.5 / 255.0,
                    "plane {plane} ({x}, {y}): {a} vs {b}"
                );
            }
        }
    }
    assert_eq!(plain.k, flipped.k, "a flip keeps K, as in Monodepth2");
}

#[test]
fn shards_cover_every_triplet_once() {
    let data = open(&split("train"), dataset(), DatasetOptions::default());
    let world = 2;
    let config = LoaderConfig {
        batch_size: 1,
        ..loader_config()
    };
    let mut seen: Vec<usize> = Vec::new();
    for rank in 0..world {
        let rank_config = LoaderConfig {
            rank,
            world_size: world,
            ..config.clone()
        };
        let indices: Vec<usize> = collect_epoch(&data, &rank_config, 3)
            .iter()
            .flat_map(|b| b.indices.clone())
            .collect();
        assert_eq!(indices, shard(data.len(), config.seed, 3, rank, world));
        assert_eq!(indices.len(), data.len() / world);
        seen.extend(indices);
    }
    let mut unique = seen.clone();
    unique.sort_unstable();
    unique.dedup();
    assert_eq!(unique.len(), seen.len(), "no triplet on two ranks");
    assert_eq!(seen.len(), data.len() / world * world);
    // A larger world still covers a permutation once per epoch.
    for world in [3, 4] {
        let mut all: Vec<usize> = (0..world)
            .flat_map(|r| shard(1000, 9, 0, r, world))
            .collect();
        all.sort_unstable();
        all.dedup();
        assert_eq!(all.len(), 1000 / world * world);
    }
}

/// A one-drive KITTI tree holding frames 0..3 of the shared dataset's first drive (left
/// camera), for tests that break files.
fn mini_tree(name: &str) -> (PathBuf, PathBuf) {
    let root = scratch(name);
    let src = KittiRaw::new(dataset());
    let dst = KittiRaw::new(&root);
    let folder = drive_folder("2011_09_26", 1);
    for frame in 0..4 {
        let from = src.image_path(&folder, frame, model::data::kitti::Side::Left, "png");
        let to = dst.image_path(&folder, frame, model::data::kitti::Side::Left, "png");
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
        model::data::kitti::Side::Left,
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

#[test]
fn ground_truth_files_round_trip() {
    let dir = scratch("gt-npz");
    let raw = KittiRaw::new(dataset());
    let entries: Vec<SplitEntry> = read_split(&split("test")).unwrap();
    let gt = export_ground_truth(&raw, &entries, GroundTruthSource::Improved, &|| {}).unwrap();
    let path = dir.join("gt_depths.npz");
    write_ground_truth(&path, &gt).unwrap();
    assert_eq!(read_ground_truth(&path).unwrap(), gt);
}

/// A deterministic imperfect prediction: the dense depth at half resolution, scaled and with
/// multiplicative noise, as disparity (sky gets a far depth).
fn imperfect_disparities(raw: &KittiRaw, entries: &[SplitEntry]) -> Array {
    let mut shape = (0, 0);
    let mut data = Vec::new();
    for (i, e) in entries.iter().enumerate() {
        let dense = read_depth_png(&raw.improved_depth_path(&e.folder, e.frame, e.side)).unwrap();
        let (h, w) = (dense.height / 2, dense.width / 2);
        shape = (h, w);
        for y in 0..h {
            for x in 0..w {
                let d = dense.data[(2 * y) * dense.width + 2 * x];
                let depth = if d > 0.0 { d } else { 150.0 };
                let hash = (i * 7919 + y * 104_729 + x * 1_299_709) % 1000;
                let noise = 1.0 + 0.2 * (hash as f32 / 1000.0 - 0.5);
                data.push(0.37 / (depth * noise));
            }
        }
    }
    Array::new(vec![entries.len(), shape.0, shape.1], data)
}

#[test]
#[ignore = "needs python3 with numpy, opencv-python (cv2) and scipy"]
fn agrees_with_python_monodepth2_reference() {
    let dir = scratch("python-reference");
    let root = dir.join("data");
    let mut config = synth_config(23);
    config.drives = 3;
    config.frames = 12;
    config.width = 621;
    config.height = 188;
    generate(&root, &config, &|| {}).unwrap();
    let split_file = root.join("splits/synth/test_files.txt");
    let entries = read_split(&split_file).unwrap();
    let raw = KittiRaw::new(&root);
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/py/monodepth2_reference.py");
    let python = |args: &[&str]| {
        let status = Command::new("python3")
            .arg(&script)
            .args(args)
            .status()
            .expect("python3 runs");
        assert!(status.success(), "python3 {args:?} failed");
    };
    let s = |p: &Path| p.display().to_string();

    // export-gt: the reference's generate_depth_map gives the same maps.
    let gt_path = dir.join("gt_velodyne.npz");
    let ref_gt_path = dir.join("gt_velodyne_reference.npz");
    run_monodist(&[
        "export-gt",
        "--data-path",
        &s(&root),
        "--split-file",
        &s(&split_file),
        "--out",
        &s(&gt_path),
    ]);
    python(&[
        "export-gt",
        "--data-path",
        &s(&root),
        "--split",
        &s(&split_file),
        "--out",
        &s(&ref_gt_path),
    ]);
    assert_eq!(
        read_ground_truth(&gt_path).unwrap(),
        read_ground_truth(&ref_gt_path).unwrap()
    );
    let improved_path = dir.join("gt_improved.npz");
    run_monodist(&[
        "export-gt",
        "--data-path",
        &s(&root),
        "--split-file",
        &s(&split_file),
        "--source",
        "improved",
        "--out",
        &s(&improved_path),
    ]);

    let pred = dir.join("pred_disps.npy");
    write_npy(&pred, &imperfect_disparities(&raw, &entries)).unwrap();
    let mut worst: f64 = 0.0;
    for (protocol, gt) in [("eigen", &gt_path), ("eigen_benchmark", &improved_path)] {
        let ours = dir.join(format!("{protocol}.json"));
        let reference = dir.join(format!("{protocol}_reference.json"));
        let table = run_monodist(&[
            "evaluate",
            "--pred-disps",
            &s(&pred),
            "--gt",
            &s(gt),
            "--protocol",
            &protocol.replace('_', "-"),
            "--split-file",
            &s(&split_file),
            "--out",
            &s(&ours),
        ]);
        println!("{protocol}:\n{table}");
        python(&[
            "evaluate",
            "--pred-disps",
            &s(&pred),
            "--gt",
            &s(gt),
            "--protocol",
            protocol,
            "--out",
            &s(&reference),
        ]);
        let (ours, reference) = (read_json(&ours), read_json(&reference));
        let names = ["abs_rel", "sq_rel", "rmse", "rmse_log", "a1", "a2", "a3"];
        worst = worst.max(largest_metric_difference(
            protocol, &names, &ours, &reference,
        ));
        let (a, b) = (
            ours["scale_ratio_median"].as_f64().unwrap(),
            reference["scale_ratio_median"].as_f64().unwrap(),
        );
        assert!((a - b).abs() <= 1e-4 * b.abs(), "ratio {a} vs {b}");
    }

    // Make3D: MATLAB ground truth through scipy on the reference side.
    let (make3d, cropped) = make3d_root("python-reference-make3d", 3);
    let (h, w) = (64, 192);
    let disps: Vec<f32> = cropped
        .iter()
        .enumerate()
        .flat_map(|(i, c)| {
            (0..h * w).map(move |p| {
                let (y, x) = (p / w * 21 / h, p % w * 305 / w);
                let noise = 1.0 + 0.3 * (((i * 31 + p * 7) % 101) as f32 / 101.0 - 0.5);
                0.2 / (c[y * 305 + x] * noise)
            })
        })
        .collect();
    let pred = make3d.join("pred.npy");
    write_npy(&pred, &Array::new(vec![3, h, w], disps)).unwrap();
    let ours = make3d.join("ours.json");
    let reference = make3d.join("reference.json");
    // The two command lines take the same arguments.
    let (make3d_root, pred_path) = (s(&make3d), s(&pred));
    let evaluate = [
        "evaluate",
        "--protocol",
        "make3d",
        "--make3d-root",
        &make3d_root,
        "--pred-disps",
        &pred_path,
        "--out",
    ];
    run_monodist(&[&evaluate[..], &[&s(&ours)]].concat());
    python(&[&evaluate[..], &[&s(&reference)]].concat());
    let (ours, reference) = (read_json(&ours), read_json(&reference));
    let names = ["abs_rel", "sq_rel", "rmse", "rmse_log10"];
    worst = worst.max(largest_metric_difference(
        "make3d", &names, &ours, &reference,
    ));
    println!("largest metric difference: {worst:.3e}");
}

fn read_json(path: &Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap()
}

/// Asserts that every named metric of two evaluation reports agrees to 1e-4 and returns the
/// largest difference.
fn largest_metric_difference(
    protocol: &str,
    names: &[&str],
    ours: &serde_json::Value,
    reference: &serde_json::Value,
) -> f64 {
    let mut worst: f64 = 0.0;
    for name in names {
        let a = ours["metrics"][name].as_f64().unwrap();
        let b = reference["metrics"][name].as_f64().unwrap();
        println!(
            "{protocol} {name}: monodist {a:.9} reference {b:.9} |diff| {:.2e}",
            (a - b).abs()
        );
        assert!((a - b).abs() <= 1e-4, "{protocol} {name}: {a} vs {b}");
        worst = worst.max((a - b).abs());
    }
    worst
}

fn run_monodist(args: &[&str]) -> String {
    let out = Command::new(env!("CARGO_BIN_EXE_monodist"))
        .args(args)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "monodist {args:?}: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8(out.stdout).unwrap()
}

fn mirror_rows(data: &[f32], width: usize) -> Vec<f32> {
    data.chunks_exact(width)
        .flat_map(|row| row.iter().rev().copied())
        .collect()
}

#[test]
fn predict_runs_the_network_and_feeds_evaluate() {
    use burn::tensor::{Tensor, TensorData};
    use model::backend::Cpu;
    use model::config::TrainConfig;
    use model::nets::{Monodepth, MonodepthConfig};

    let dir = scratch("predict");
    // The encoder's 1/32 scale needs at least 2 x 2 for its reflection padding.
    let (h, w) = (64, 192);
    let device = Default::default();
    let net: Monodepth<Cpu> = MonodepthConfig::new().init(&device);
    // A checkpoint folder as the coordinator writes it.
    let checkpoint = dir.join("epoch-0001");
    std::fs::create_dir_all(&checkpoint).unwrap();
    model::weights::save_module(&net, &checkpoint.join("weights.safetensors")).unwrap();
    let mut config = TrainConfig::baseline(dataset().to_path_buf(), split("train"));
    config.height = h;
    config.width = w;
    // As an earlier monodist wrote it: without a setting added since.
    let mut recorded = serde_json::to_value(&config).unwrap();
    recorded["method"]
        .as_object_mut()
        .unwrap()
        .remove("sources");
    std::fs::write(checkpoint.join("config.json"), recorded.to_string()).unwrap();

    let s = |p: &Path| p.display().to_string();
    let test_split = split("test");
    let common = [
        "--weights",
        &s(&checkpoint),
        "--split-file",
        &s(&test_split),
        "--data-path",
        &s(dataset()),
    ];
    let plain = dir.join("pred.npy");
    let post = dir.join("pred_pp.npy");
    run_monodist(&[&["predict"][..], &common, &["--out", &s(&plain)]].concat());
    run_monodist(
        &[
            &["predict"][..],
            &common,
            &["--out", &s(&post), "--post-process"],
        ]
        .concat(),
    );
    let plain = model::data::npy::read_npy(&plain).unwrap();
    let post = model::data::npy::read_npy(&post).unwrap();
    let entries = read_split(&test_split).unwrap();
    assert_eq!(plain.shape, vec![entries.len(), h, w]);

    // The first line by hand: the image and its mirror through the network.
    let input = load_input(&KittiRaw::new(dataset()), &entries[0], h, w).unwrap();
    let both = [input.clone(), mirror_rows(&input, w)].concat();
    let images = Tensor::<Cpu, 4>::from_data(TensorData::new(both, [2, 3, h, w]), &device);
    let out: Vec<f32> = net.depth.forward(images).disps[0]
        .clone()
        .into_data()
        .into_vec()
        .unwrap();
    let scaled: Vec<f32> = out
        .iter()
        .map(|&d| disp_to_depth(d, MIN_DEPTH, MAX_DEPTH).0)
        .collect();
    let (direct, mirrored) = scaled.split_at(h * w);
    let expected_post = post_process_disparity(direct, &mirror_rows(mirrored, w), h, w);
    for i in 0..h * w {
        assert!((plain.data[i] - direct[i]).abs() < 1e-5, "pixel {i}");
        assert!(
            (post.data[i] - expected_post[i]).abs() < 1e-5,
            "post-processed pixel {i}"
        );
        assert!((1.0 / MAX_DEPTH..=1.0 / MIN_DEPTH).contains(&plain.data[i]));
    }

    // `evaluate --weights` is `predict` then `evaluate --pred-disps`.
    let gt = dir.join("gt.npz");
    let raw = KittiRaw::new(dataset());
    let depths = export_ground_truth(&raw, &entries, GroundTruthSource::Improved, &|| {}).unwrap();
    write_ground_truth(&gt, &depths).unwrap();
    let evaluate = ["evaluate", "--protocol", "eigen-benchmark", "--gt", &s(&gt)];
    let from_file = dir.join("from_file.json");
    let from_weights = dir.join("from_weights.json");
    run_monodist(
        &[
            &evaluate[..],
            &[
                "--pred-disps",
                &s(&dir.join("pred.npy")),
                "--out",
                &s(&from_file),
            ],
        ]
        .concat(),
    );
    run_monodist(&[&evaluate[..], &common, &["--out", &s(&from_weights)]].concat());
    assert_eq!(
        std::fs::read_to_string(from_file).unwrap(),
        std::fs::read_to_string(from_weights).unwrap()
    );
}

/// A MATLAB level-5 file holding one double array (uncompressed), as Make3D's
/// `depth_sph_corr-*.mat` files: `dims` in MATLAB order, `values` column-major.
fn write_mat(path: &Path, name: &str, dims: &[u32], values: &[f64]) {
    fn element(kind: u32, payload: &[u8]) -> Vec<u8> {
        let mut out = kind.to_le_bytes().to_vec();
        out.extend((payload.len() as u32).to_le_bytes());
        out.extend(payload);
        out.resize(out.len().next_multiple_of(8), 0);
        out
    }
    const MI_INT8: u32 = 1;
    const MI_INT32: u32 = 5;
    const MI_UINT32: u32 = 6;
    const MI_DOUBLE: u32 = 9;
    const MI_MATRIX: u32 = 14;
    const MX_DOUBLE_CLASS: u32 = 6;
    let mut matrix = element(MI_UINT32, &[MX_DOUBLE_CLASS.to_le_bytes(), [0; 4]].concat());
    matrix.extend(element(
        MI_INT32,
        &dims
            .iter()
            .flat_map(|d| d.to_le_bytes())
            .collect::<Vec<_>>(),
    ));
    matrix.extend(element(MI_INT8, name.as_bytes()));
    matrix.extend(element(
        MI_DOUBLE,
        &values
            .iter()
            .flat_map(|v| v.to_le_bytes())
            .collect::<Vec<_>>(),
    ));
    let mut file = format!(
        "{:<116}",
        "MATLAB 5.0 MAT-file, written by monodist's tests"
    )
    .into_bytes();
    file.extend([0u8; 8]);
    file.extend(0x0100u16.to_le_bytes());
    file.extend(b"IM");
    file.extend(element(MI_MATRIX, &matrix));
    std::fs::create_dir_all(path.parent().unwrap()).unwrap();
    std::fs::write(path, file).unwrap();
}

/// A Make3D root with `n` test images: depth grids (55 x 305 x 4, depth in channel 4) and the
/// list; returns the root and the cropped (rows 17..38) depths, row-major.
fn make3d_root(name: &str, n: usize) -> (PathBuf, Vec<Vec<f32>>) {
    let root = scratch(name);
    let mut names = String::new();
    let mut cropped = Vec::new();
    for i in 0..n {
        let image = format!("10.21op2-p-{i:03}t000");
        names.push_str(&format!("img-{image}.jpg\n"));
        let depth = |r: usize, c: usize| 1.0 + (r as f64) * 0.9 + (c / 61) as f64 * 7.0 + i as f64;
        let (rows, cols) = (55, 305);
        let mut values = vec![0.0; rows * cols * 4];
        for k in 0..4 {
            for c in 0..cols {
                for r in 0..rows {
                    // Channels 1-3 hold the 3-D position; channel 4 the depth.
                    values[r + rows * (c + cols * k)] = if k == 3 { depth(r, c) } else { -1.0 };
                }
            }
        }
        let path = root
            .join("Gridlaserdata")
            .join(format!("depth_sph_corr-{image}.mat"));
        write_mat(&path, "Position3DGrid", &[55, 305, 4], &values);
        cropped.push(
            (17..38)
                .flat_map(|r| (0..cols).map(move |c| depth(r, c) as f32))
                .collect(),
        );
    }
    std::fs::write(root.join("make3d_test_files.txt"), names).unwrap();
    (root, cropped)
}

#[test]
fn make3d_reads_mat_ground_truth_and_scores_a_perfect_prediction() {
    let (root, cropped) = make3d_root("make3d", 2);
    let gt = model::eval::make3d::read_ground_truth(&root).unwrap();
    assert_eq!(gt.len(), 2);
    assert_eq!((gt[0].height, gt[0].width), (21, 305));
    assert_eq!(gt[1].data, cropped[1]);
    // Predicted at twice the resolution: nearest resizing picks exact values back.
    let (h, w) = (42, 610);
    let disps: Vec<f32> = cropped
        .iter()
        .flat_map(|c| (0..h * w).map(move |p| 1.0 / c[(p / w / 2) * 305 + p % w / 2]))
        .collect();
    let pred = root.join("pred.npy");
    write_npy(&pred, &Array::new(vec![2, h, w], disps)).unwrap();
    let json = root.join("make3d.json");
    let s = |p: &Path| p.display().to_string();
    let table = run_monodist(&[
        "evaluate",
        "--protocol",
        "make3d",
        "--make3d-root",
        &s(&root),
        "--pred-disps",
        &s(&pred),
        "--out",
        &s(&json),
    ]);
    assert!(table.contains("rmse_log10"), "{table}");
    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    for name in ["abs_rel", "sq_rel", "rmse", "rmse_log10"] {
        let v = report["metrics"][name].as_f64().unwrap();
        // 1 / (1 / d) in f32 is exact to an ulp or so (4e-6 at 60 m).
        assert!(v.abs() < 1e-5, "{name} = {v}");
    }
    // A file that is not a MAT file is an error naming it.
    let broken = root.join("Gridlaserdata/depth_sph_corr-10.21op2-p-001t000.mat");
    std::fs::write(&broken, b"not a mat file").unwrap();
    let err = model::eval::make3d::read_ground_truth(&root)
        .unwrap_err()
        .to_string();
    assert!(err.contains(&s(&broken)), "{err}");
}
