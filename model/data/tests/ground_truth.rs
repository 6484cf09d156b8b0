//! Ground truth: velodyne projection against the renderer's dense depth, and its files.

mod common;

use common::*;
use data::gt::{
    GroundTruthSource, VelodyneDepth, export_ground_truth, read_depth_png, read_ground_truth,
    write_ground_truth,
};
use data::kitti::{KittiRaw, SplitEntry, read_split};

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
fn ground_truth_files_round_trip() {
    let dir = scratch("gt-npz");
    let raw = KittiRaw::new(dataset());
    let entries: Vec<SplitEntry> = read_split(&split("test")).unwrap();
    let gt = export_ground_truth(&raw, &entries, GroundTruthSource::Improved, &|| {}).unwrap();
    let path = dir.join("gt_depths.npz");
    write_ground_truth(&path, &gt).unwrap();
    assert_eq!(read_ground_truth(&path).unwrap(), gt);
}
