//! `monodist evaluate --eval-split` on Monodepth2's `splits/` layout, and its own pickled
//! `gt_depths.npz` refused with the way out.

#[path = "../../data/tests/common/mod.rs"]
mod common;
mod run;

use std::io::Write;
use std::path::{Path, PathBuf};

use common::{dataset, scratch, split};
use data::gt::{GroundTruthSource, export_ground_truth, write_ground_truth};
use data::kitti::{KittiRaw, read_split};
use data::npy::{Array, write_npy};
use run::{monodist, s};

fn read_json(path: &Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap()
}

/// `splits/<name>/test_files.txt` holding the fixture's test split.
fn split_folder(splits: &Path, name: &str) -> PathBuf {
    let folder = splits.join(name);
    std::fs::create_dir_all(&folder).unwrap();
    std::fs::copy(split("test"), folder.join("test_files.txt")).unwrap();
    folder
}

/// Disparities of the improved ground truth (a far value where it has none), N x H x W, and
/// that ground truth written to `gt`.
fn disparities_and_gt(gt: &Path) -> Array {
    let entries = read_split(&split("test")).unwrap();
    let raw = KittiRaw::new(dataset());
    let depths = export_ground_truth(&raw, &entries, GroundTruthSource::Improved, &|| {}).unwrap();
    write_ground_truth(gt, &depths).unwrap();
    let (h, w) = (depths[0].height, depths[0].width);
    let data = depths
        .iter()
        .flat_map(|d| d.data.iter().map(|&g| if g > 0.0 { 1.0 / g } else { 0.01 }))
        .collect();
    Array::new(vec![depths.len(), h, w], data)
}

#[test]
fn eval_split_reads_monodepth2s_split_folder() {
    let dir = scratch("eval-split");
    let splits = dir.join("splits");
    let folder = split_folder(&splits, "eigen_benchmark");
    let pred = dir.join("pred.npy");
    write_npy(&pred, &disparities_and_gt(&folder.join("gt_depths.npz"))).unwrap();
    let evaluate = |extra: &[&str], json: &Path| {
        let (pred, json_path) = (s(&pred), s(json));
        let args = [
            &["evaluate", "--pred-disps", &pred, "--out", &json_path][..],
            extra,
        ]
        .concat();
        let run = monodist(&args);
        assert!(
            run.status.success(),
            "{args:?}: {}",
            String::from_utf8_lossy(&run.stderr)
        );
        read_json(json)
    };

    // The split file, its protocol and (without --gt) the gt_depths.npz beside it.
    let by_name = evaluate(
        &[
            "--eval-split",
            "eigen_benchmark",
            "--splits-dir",
            &s(&splits),
        ],
        &dir.join("by_name.json"),
    );
    let spelled_out = evaluate(
        &[
            "--split-file",
            &s(&folder.join("test_files.txt")),
            "--gt",
            &s(&folder.join("gt_depths.npz")),
            "--protocol",
            "eigen-benchmark",
        ],
        &dir.join("spelled_out.json"),
    );
    assert_eq!(by_name, spelled_out);
    assert_eq!(by_name["protocol"], "eigen_benchmark");
    let lines = read_split(&split("test")).unwrap().len();
    assert_eq!(by_name["images"], lines);

    // An explicit --protocol wins over the split's.
    let eigen = evaluate(
        &[
            "--eval-split",
            "eigen_benchmark",
            "--splits-dir",
            &s(&splits),
            "--protocol",
            "eigen",
        ],
        &dir.join("eigen.json"),
    );
    assert_eq!(eigen["protocol"], "eigen");

    // A split the folder lacks is named with the file looked for.
    let run = monodist(&[
        "evaluate",
        "--eval-split",
        "eigen",
        "--splits-dir",
        &s(&splits),
        "--pred-disps",
        &s(&pred),
    ]);
    let stderr = String::from_utf8_lossy(&run.stderr);
    assert!(!run.status.success());
    assert!(
        stderr.contains(&s(&splits.join("eigen/test_files.txt"))),
        "{stderr}"
    );
}

/// An `.npz` as Monodepth2's `export_gt_depth.py` writes it: `np.savez_compressed(path,
/// data=np.array(gt_depths))`, one object array of maps of differing sizes, which NumPy
/// pickles. The pickle is cut short: only the header should ever be looked at.
fn write_pickled_npz(path: &Path) {
    let mut header = "{'descr': '|O', 'fortran_order': False, 'shape': (2,), }".to_string();
    let unpadded = 10 + header.len() + 1;
    header.push_str(&" ".repeat((64 - unpadded % 64) % 64));
    header.push('\n');
    let mut npy = b"\x93NUMPY\x01\x00".to_vec();
    npy.extend((header.len() as u16).to_le_bytes());
    npy.extend(header.as_bytes());
    npy.extend(b"\x80\x03cnumpy.core.multiarray\n_reconstruct\nq\x00cnumpy\nndarray\nq\x01");
    let mut zip = zip::ZipWriter::new(std::fs::File::create(path).unwrap());
    let options = zip::write::SimpleFileOptions::default()
        .compression_method(zip::CompressionMethod::Deflated);
    zip.start_file("data.npy", options).unwrap();
    zip.write_all(&npy).unwrap();
    zip.finish().unwrap();
}

#[test]
fn monodepth2s_pickled_gt_is_refused_naming_export_gt() {
    let dir = scratch("eval-split-pickle");
    let splits = dir.join("splits");
    let folder = split_folder(&splits, "eigen");
    let pred = dir.join("pred.npy");
    write_npy(&pred, &disparities_and_gt(&dir.join("ours.npz"))).unwrap();
    let pickled = folder.join("gt_depths.npz");
    write_pickled_npz(&pickled);

    let run = monodist(&[
        "evaluate",
        "--eval-split",
        "eigen",
        "--splits-dir",
        &s(&splits),
        "--pred-disps",
        &s(&pred),
    ]);
    let stderr = String::from_utf8_lossy(&run.stderr);
    assert!(!run.status.success());
    for needle in [
        s(&pickled),
        "pickled NumPy object array".into(),
        "monodist export-gt".into(),
        // The advice fills in the split that was asked for.
        s(&folder.join("test_files.txt")),
    ] {
        assert!(stderr.contains(&needle), "no `{needle}` in: {stderr}");
    }

    // Before any prediction: the checkpoint it would predict with is never looked at.
    let run = monodist(&[
        "evaluate",
        "--eval-split",
        "eigen",
        "--splits-dir",
        &s(&splits),
        "--weights",
        &s(&dir.join("no-such-checkpoint")),
        "--data-path",
        &s(&dir),
    ]);
    let stderr = String::from_utf8_lossy(&run.stderr);
    assert!(
        !run.status.success() && stderr.contains("pickled NumPy object array"),
        "{stderr}"
    );

    // A file that is merely broken keeps its own error.
    let broken = dir.join("broken.npz");
    std::fs::write(&broken, b"PK not really").unwrap();
    let run = monodist(&["evaluate", "--gt", &s(&broken), "--pred-disps", &s(&pred)]);
    let stderr = String::from_utf8_lossy(&run.stderr);
    assert!(!run.status.success());
    assert!(
        stderr.contains(&s(&broken)) && !stderr.contains("pickled"),
        "{stderr}"
    );
}
