//! The seven depth metrics of Eigen et al., exactly as Monodepth2's `compute_errors`, summed in
//! f64.

use serde::Serialize;

/// The seven metrics of one image (or their mean over images).
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize)]
pub struct DepthErrors {
    /// mean(|gt - pred| / gt)
    pub abs_rel: f64,
    /// mean((gt - pred)^2 / gt)
    pub sq_rel: f64,
    /// sqrt(mean((gt - pred)^2))
    pub rmse: f64,
    /// sqrt(mean((ln gt - ln pred)^2))
    pub rmse_log: f64,
    /// Share of pixels with max(gt / pred, pred / gt) < 1.25 (a2: 1.25^2, a3: 1.25^3).
    pub a1: f64,
    /// Share of pixels with max(gt / pred, pred / gt) < 1.25^2.
    pub a2: f64,
    /// Share of pixels with max(gt / pred, pred / gt) < 1.25^3.
    pub a3: f64,
}

impl DepthErrors {
    /// Metric names, in Monodepth2's column order (that of [`values`](Self::values)).
    pub const NAMES: [&'static str; 7] =
        ["abs_rel", "sq_rel", "rmse", "rmse_log", "a1", "a2", "a3"];

    /// The metrics in the order of [`NAMES`](Self::NAMES).
    pub fn values(&self) -> [f64; 7] {
        [
            self.abs_rel,
            self.sq_rel,
            self.rmse,
            self.rmse_log,
            self.a1,
            self.a2,
            self.a3,
        ]
    }
}

/// The metrics of one image's valid pixels; `gt` and `pred` are positive depths of equal
/// length (callers mask and clamp first, as Monodepth2 does).
pub fn compute_depth_errors(gt: &[f32], pred: &[f32]) -> DepthErrors {
    assert_eq!(gt.len(), pred.len(), "gt and pred must pair up");
    assert!(!gt.is_empty(), "no valid pixels to evaluate");
    let (mut a1, mut a2, mut a3) = (0usize, 0usize, 0usize);
    let (mut sq, mut sq_log, mut abs_rel, mut sq_rel) = (0.0f64, 0.0f64, 0.0f64, 0.0f64);
    for (&g, &p) in gt.iter().zip(pred) {
        let (g, p) = (f64::from(g), f64::from(p));
        let thresh = (g / p).max(p / g);
        a1 += usize::from(thresh < 1.25);
        a2 += usize::from(thresh < 1.25 * 1.25);
        a3 += usize::from(thresh < 1.25 * 1.25 * 1.25);
        let diff = g - p;
        sq += diff * diff;
        let log_diff = g.ln() - p.ln();
        sq_log += log_diff * log_diff;
        abs_rel += diff.abs() / g;
        sq_rel += diff * diff / g;
    }
    let n = gt.len() as f64;
    DepthErrors {
        abs_rel: abs_rel / n,
        sq_rel: sq_rel / n,
        rmse: (sq / n).sqrt(),
        rmse_log: (sq_log / n).sqrt(),
        a1: a1 as f64 / n,
        a2: a2 as f64 / n,
        a3: a3 as f64 / n,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn perfect_prediction() {
        let gt = [1.0, 5.0, 79.0];
        let e = compute_depth_errors(&gt, &gt);
        assert_eq!(e.abs_rel, 0.0);
        assert_eq!(e.rmse, 0.0);
        assert_eq!((e.a1, e.a2, e.a3), (1.0, 1.0, 1.0));
    }

    #[test]
    fn hand_computed_values() {
        // gt 2, pred 1: thresh 2 (fails a1, a2 = 1.5625 fails, a3 = 1.953 fails);
        // gt 4, pred 5: thresh 1.25 (not < 1.25, passes a2).
        let e = compute_depth_errors(&[2.0, 4.0], &[1.0, 5.0]);
        assert!((e.abs_rel - (0.5 + 0.25) / 2.0).abs() < 1e-12);
        assert!((e.sq_rel - (0.5 + 0.25) / 2.0).abs() < 1e-12);
        assert!((e.rmse - 1.0).abs() < 1e-12);
        let log = ((2f64.ln()).powi(2) + (4f64.ln() - 5f64.ln()).powi(2)) / 2.0;
        assert!((e.rmse_log - log.sqrt()).abs() < 1e-12);
        assert_eq!((e.a1, e.a2, e.a3), (0.0, 0.5, 0.5));
    }
}
