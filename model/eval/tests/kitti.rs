//! The KITTI protocols on the synthetic dataset's exact ground truth.

#[path = "../../data/tests/common/mod.rs"]
mod common;

use common::*;
use data::gt::{GroundTruthSource, VelodyneDepth, export_ground_truth};
use data::kitti::{KittiRaw, read_split};
use data::npy::Array;
use eval::{KittiProtocol, Scaling, evaluate_kitti};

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
