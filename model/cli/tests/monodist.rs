//! `monodist predict` and `monodist evaluate` as a user runs them (KITTI and Make3D), and the
//! evaluation against a Python implementation of Monodepth2's.

#[path = "../../data/tests/common/mod.rs"]
mod common;
mod run;

use std::path::{Path, PathBuf};
use std::process::Command;

use common::*;
use data::gt::{
    GroundTruthSource, export_ground_truth, read_depth_png, read_ground_truth, write_ground_truth,
};
use data::kitti::{KittiRaw, SplitEntry, read_split};
use data::npy::{Array, write_npy};
use data::synth::generate;
use eval::make3d::Make3dProtocol;
use eval::predict::{MAX_DEPTH, MIN_DEPTH, load_input};
use eval::{disp_to_depth, post_process_disparity};
use run::monodist_ok;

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
    monodist_ok(&[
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
    monodist_ok(&[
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
        let table = monodist_ok(&[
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
    monodist_ok(&[&evaluate[..], &[&s(&ours)]].concat());
    python(&[&evaluate[..], &[&s(&reference)]].concat());
    let (ours, reference) = (read_json(&ours), read_json(&reference));
    let names = ["abs_rel", "sq_rel", "rmse", "rmse_log10"];
    worst = worst.max(largest_metric_difference(
        "make3d", &names, &ours, &reference,
    ));
    // The SRD authors' protocol: whole grids, KITTI's seven metrics.
    let ours = make3d.join("ours_authors.json");
    let reference = make3d.join("reference_authors.json");
    let root = [
        "--make3d-root",
        &make3d_root,
        "--pred-disps",
        &pred_path,
        "--out",
    ];
    monodist_ok(
        &[
            &["evaluate", "--protocol", "authors"][..],
            &root,
            &[&s(&ours)],
        ]
        .concat(),
    );
    let protocol = ["evaluate", "--protocol", "make3d_authors"];
    python(&[&protocol[..], &root, &[&s(&reference)]].concat());
    let (ours, reference) = (read_json(&ours), read_json(&reference));
    let names = ["abs_rel", "sq_rel", "rmse", "rmse_log", "a1", "a2", "a3"];
    worst = worst.max(largest_metric_difference(
        "make3d_authors",
        &names,
        &ours,
        &reference,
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

fn mirror_rows(data: &[f32], width: usize) -> Vec<f32> {
    data.chunks_exact(width)
        .flat_map(|row| row.iter().rev().copied())
        .collect()
}

#[test]
fn predict_runs_the_network_and_feeds_evaluate() {
    use burn::tensor::{Tensor, TensorData};
    use config::{MonodepthConfig, TrainConfig};
    use model::backend::Cpu;
    use model::nets::Monodepth;

    let dir = scratch("predict");
    // The encoder's 1/32 scale needs at least 2 x 2 for its reflection padding.
    let (h, w) = (64, 192);
    let device = Default::default();
    let net = Monodepth::<Cpu>::init(&MonodepthConfig::default(), &device);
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
    monodist_ok(&[&["predict"][..], &common, &["--out", &s(&plain)]].concat());
    monodist_ok(
        &[
            &["predict"][..],
            &common,
            &["--out", &s(&post), "--post-process"],
        ]
        .concat(),
    );
    let plain = data::npy::read_npy(&plain).unwrap();
    let post = data::npy::read_npy(&post).unwrap();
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
    monodist_ok(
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
    monodist_ok(&[&evaluate[..], &common, &["--out", &s(&from_weights)]].concat());
    assert_eq!(
        std::fs::read_to_string(from_file).unwrap(),
        std::fs::read_to_string(from_weights).unwrap()
    );
}

/// A checkpoint trained with another depth range than Monodepth2's predicts over that range,
/// as a bare weights file told it with --min-depth/--max-depth does; flags contradicting the
/// checkpoint's range are refused.
#[test]
fn a_checkpoint_predicts_over_the_depth_range_it_was_trained_with() {
    use config::{MonodepthConfig, TrainConfig};
    use model::backend::Cpu;
    use model::nets::Monodepth;

    let dir = scratch("depth-range");
    let net = Monodepth::<Cpu>::init(&MonodepthConfig::default(), &Default::default());
    let checkpoint = dir.join("epoch-0001");
    std::fs::create_dir_all(&checkpoint).unwrap();
    let weights = checkpoint.join("weights.safetensors");
    model::weights::save_module(&net, &weights).unwrap();
    let mut config = TrainConfig::baseline(dataset().to_path_buf(), split("train"));
    (config.height, config.width) = (64, 192);
    (config.loss.min_depth, config.loss.max_depth) = (0.5, 20.0);
    let json = serde_json::to_string(&config).unwrap();
    std::fs::write(checkpoint.join("config.json"), json).unwrap();

    let s = |p: &Path| p.display().to_string();
    let predicted = |weights: &Path, flags: &[&str], name: &str| {
        let out = dir.join(name);
        let common = ["predict", "--split-file", &s(&split("test"))];
        let data = ["--data-path", &s(dataset()), "--weights", &s(weights)];
        let size = ["--height", "64", "--width", "192", "--out", &s(&out)];
        monodist_ok(&[&common[..], &data, &size, flags].concat());
        data::npy::read_npy(&out).unwrap()
    };
    let trained = predicted(&checkpoint, &[], "checkpoint.npy");
    let told = predicted(
        &weights,
        &["--min-depth", "0.5", "--max-depth", "20"],
        "told.npy",
    );
    let monodepth2 = predicted(&weights, &[], "monodepth2.npy");
    assert_eq!(trained.data, told.data);
    // The same sigmoid output over both ranges: scaled = 1/max + (1/min - 1/max) * sigmoid.
    let sigmoid =
        |scaled: f32, (min, max): (f32, f32)| (scaled - 1.0 / max) / (1.0 / min - 1.0 / max);
    for (ours, theirs) in trained.data.iter().zip(&monodepth2.data).take(500) {
        assert!((1.0 / 20.0..=1.0 / 0.5).contains(ours), "{ours}");
        let (a, b) = (
            sigmoid(*ours, (0.5, 20.0)),
            sigmoid(*theirs, (MIN_DEPTH, MAX_DEPTH)),
        );
        assert!((a - b).abs() < 1e-4, "{a} against {b}");
    }

    let refused = run::monodist(&[
        "predict",
        "--split-file",
        &s(&split("test")),
        "--data-path",
        &s(dataset()),
        "--weights",
        &s(&checkpoint),
        "--max-depth",
        "100",
    ]);
    assert!(!refused.status.success());
    let stderr = String::from_utf8_lossy(&refused.stderr);
    assert!(
        stderr.contains("was trained with depths 0.5 to 20"),
        "{stderr}"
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

/// A Make3D root with `n` test images, in Make3D's file formats: depth grids (55 x 305 x 4,
/// depth in channel 4), the images (portrait JPEGs, as Make3D's, smaller) and Monodepth2's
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
        let picture = image::RgbImage::from_fn(96, 128, |x, y| {
            image::Rgb([
                (x * 2) as u8,
                (y * 2) as u8,
                (40 * i as u32 + x * y / 64) as u8,
            ])
        });
        let jpeg = root.join("Test134").join(format!("img-{image}.jpg"));
        std::fs::create_dir_all(jpeg.parent().unwrap()).unwrap();
        picture.save(&jpeg).unwrap();
        cropped.push(
            (17..38)
                .flat_map(|r| (0..cols).map(move |c| depth(r, c) as f32))
                .collect(),
        );
    }
    std::fs::write(root.join("make3d_test_files.txt"), names).unwrap();
    (root, cropped)
}

/// `evaluate --eval-split make3d --weights`: Make3D's test set as downloaded (no list: the
/// images in Test134/) predicted and scored by either protocol, the same as scoring the
/// disparities of inputs made here by each protocol's rule (Monodepth2's: the 2:1 centre crop;
/// the authors': the whole image).
#[test]
fn make3d_predicts_its_test_set_and_scores_it_by_either_protocol() {
    use config::{MonodepthConfig, TrainConfig};
    use data::image_io::{read_rgb, resize_rgb, write_planar};
    use eval::predict::{DepthRange, predict_batch};
    use model::backend::Cpu;
    use model::nets::Monodepth;

    let (root, _) = make3d_root("make3d-e2e", 2);
    std::fs::remove_file(root.join("make3d_test_files.txt")).unwrap();
    let (h, w) = (64, 96);
    let device = Default::default();
    let net = Monodepth::<Cpu>::init(&MonodepthConfig::default(), &device);
    let checkpoint = root.join("epoch-0001");
    std::fs::create_dir_all(&checkpoint).unwrap();
    model::weights::save_module(&net, &checkpoint.join("weights.safetensors")).unwrap();
    let mut config = TrainConfig::baseline(dataset().to_path_buf(), split("train"));
    (config.height, config.width) = (h, w);
    std::fs::write(
        checkpoint.join("config.json"),
        serde_json::to_string(&config).unwrap(),
    )
    .unwrap();

    let s = |p: &Path| p.display().to_string();
    let mut names: Vec<String> = std::fs::read_dir(root.join("Test134"))
        .unwrap()
        .map(|e| e.unwrap().path().display().to_string())
        .collect();
    names.sort();
    for (protocol, crop) in [("monodepth2", true), ("authors", false)] {
        let by_weights = root.join(format!("{protocol}-weights.json"));
        let by_disps = root.join(format!("{protocol}-disps.json"));
        let make3d = ["evaluate", "--eval-split", "make3d", "--protocol", protocol];
        let data = ["--data-path", &s(&root)];
        let weights = ["--weights", &s(&checkpoint), "--out", &s(&by_weights)];
        monodist_ok(&[&make3d[..], &data, &weights].concat());

        let inputs: Vec<f32> = names
            .iter()
            .flat_map(|path| {
                let mut image = read_rgb(Path::new(path)).unwrap();
                if crop {
                    // 96 wide: the middle 48 of its 128 rows.
                    image = image::imageops::crop_imm(&image, 0, 40, 96, 48).to_image();
                }
                let mut planar = vec![0.0; 3 * h * w];
                write_planar(&resize_rgb(&image, w as u32, h as u32), &mut planar);
                planar
            })
            .collect();
        let range = DepthRange::new(MIN_DEPTH, MAX_DEPTH).unwrap();
        let disps = predict_batch(&net.depth, &device, inputs, (h, w), range, false, false).disps;
        let pred = root.join(format!("{protocol}.npy"));
        write_npy(&pred, &Array::new(vec![2, h, w], disps)).unwrap();
        let given = ["--pred-disps", &s(&pred), "--out", &s(&by_disps)];
        monodist_ok(&[&make3d[..], &data, &given].concat());

        let (a, b) = (read_json(&by_weights), read_json(&by_disps));
        assert_eq!(a["images"], 2, "{a}");
        let metrics = a["metrics"].as_object().unwrap();
        assert_eq!(metrics.len(), if crop { 4 } else { 7 }, "{a}");
        for (name, value) in metrics {
            let (x, y) = (
                value.as_f64().unwrap(),
                b["metrics"][name].as_f64().unwrap(),
            );
            assert!(
                (x - y).abs() <= 1e-6 * y.abs().max(1.0),
                "{protocol} {name}: {x} vs {y}"
            );
        }
    }
}

#[test]
fn make3d_reads_mat_ground_truth_and_scores_a_perfect_prediction() {
    let (root, cropped) = make3d_root("make3d", 2);
    let gt = eval::make3d::read_ground_truth(&root, Make3dProtocol::Monodepth2).unwrap();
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
    let table = monodist_ok(&[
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
    let err = eval::make3d::read_ground_truth(&root, Make3dProtocol::Monodepth2)
        .unwrap_err()
        .to_string();
    assert!(err.contains(&s(&broken)), "{err}");
}
