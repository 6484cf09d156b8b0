//! Parity of the depth metrics with Monodepth2's `compute_errors`, on the reference tensors
//! in `MONODIST_GOLDEN` (default `../shared/golden`, relative to the workspace).

use std::path::PathBuf;

use eval::metrics::compute_depth_errors;
use model::weights::read_safetensors;

/// Relative error of each metric.
const TOLERANCE: f64 = 1e-4;

fn golden_dir() -> PathBuf {
    std::env::var_os("MONODIST_GOLDEN")
        .map(PathBuf::from)
        .unwrap_or_else(|| {
            PathBuf::from(concat!(
                env!("CARGO_MANIFEST_DIR"),
                "/../../../shared/golden"
            ))
        })
}

#[test]
#[ignore = "needs MONODIST_GOLDEN"]
fn depth_metrics_match_reference() {
    let path = golden_dir().join("md2_golden.safetensors");
    let tensors = read_safetensors(&path).unwrap_or_else(|e| panic!("{e} (set MONODIST_GOLDEN)"));
    let values = |name: &str| tensors[name].to_vec::<f32>().unwrap();
    let m = compute_depth_errors(&values("metrics.gt"), &values("metrics.pred"));
    let ours = [m.abs_rel, m.sq_rel, m.rmse, m.rmse_log, m.a1, m.a2, m.a3];
    for (i, (a, e)) in ours.iter().zip(values("metrics.values")).enumerate() {
        let err = (a - e as f64).abs() / (e as f64).abs().max(1e-12);
        println!("metrics.values[{i}]: {a:.7} vs {e:.7} (relative {err:.2e})");
        assert!(err < TOLERANCE, "metric {i}: {a} vs {e}");
    }
}
