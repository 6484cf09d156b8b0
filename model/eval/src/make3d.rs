//! Make3D evaluation, as Monodepth2's authors shared it (nianticlabs/monodepth2 issue #89).
//!
//! Ground truth is channel 4 (depth, metres) of `Position3DGrid` in
//! `<root>/Gridlaserdata/depth_sph_corr-<name>.mat` (55 x 305), cropped to its central 21 rows
//! (the 2:1 centre crop of the images the network sees); the names come from
//! `<root>/make3d_test_files.txt` (`img-<name>.jpg` a line). Predicted disparities (one per
//! test image, any size) are inverted, resized to 21 x 305 with nearest-neighbour sampling,
//! masked to 0 < gt < 70 m, median-scaled, clamped at 70 m, and scored by abs_rel, sq_rel,
//! rmse and the RMS of log10 differences.

use std::path::Path;

use rayon::prelude::*;

use super::{EvalError, EvalReport, Scaling, resize_nearest, scale_and_clamp};
use data::DataError;
use data::gt::DepthMap;
use data::npy::Array;

/// Make3D depths are capped at 70 m.
pub const MAX_DEPTH: f32 = 70.0;
/// `Position3DGrid` is 55 x 305; the evaluated rows are `(55 - 21) / 2 .. (55 + 21) / 2`.
const GRID_SIZE: (usize, usize) = (55, 305);
const CROP_ROWS: (usize, usize) = (17, 38);

/// Make3D's metrics, in report order.
pub const METRIC_NAMES: [&str; 4] = ["abs_rel", "sq_rel", "rmse", "rmse_log10"];

/// The test image names of `<root>/make3d_test_files.txt`.
pub fn read_test_names(root: &Path) -> Result<Vec<String>, DataError> {
    let path = root.join("make3d_test_files.txt");
    let text = std::fs::read_to_string(&path).map_err(|e| DataError::io(&path, e))?;
    Ok(text
        .lines()
        .map(str::trim)
        .filter(|l| !l.is_empty())
        .map(|l| {
            let l = l.strip_prefix("img-").unwrap_or(l);
            l.strip_suffix(".jpg").unwrap_or(l).to_string()
        })
        .collect())
}

/// The depth channel of one `depth_sph_corr-*.mat`, uncropped (55 x 305).
pub fn read_grid_depth(path: &Path) -> Result<DepthMap, DataError> {
    let file = std::fs::File::open(path).map_err(|e| DataError::io(path, e))?;
    let mat = matfile::MatFile::parse(std::io::BufReader::new(file))
        .map_err(|e| DataError::format(path, format!("not a readable MATLAB v5 file: {e}")))?;
    let grid = mat
        .find_by_name("Position3DGrid")
        .ok_or_else(|| DataError::format(path, "no `Position3DGrid` variable"))?;
    let (rows, cols) = GRID_SIZE;
    if grid.size()[..] != [rows, cols, 4] {
        return Err(DataError::format(
            path,
            format!(
                "`Position3DGrid` is {:?}, expected [55, 305, 4]",
                grid.size()
            ),
        ));
    }
    let matfile::NumericData::Double { real, .. } = grid.data() else {
        return Err(DataError::format(path, "`Position3DGrid` is not double"));
    };
    // MATLAB stores column-major: element (r, c, k) at r + rows * (c + cols * k).
    let data = (0..rows * cols)
        .map(|p| real[p / cols + rows * (p % cols + cols * 3)] as f32)
        .collect();
    Ok(DepthMap {
        height: rows,
        width: cols,
        data,
    })
}

/// The evaluated central rows of a 55 x 305 depth grid.
pub fn crop(grid: &DepthMap) -> DepthMap {
    let (r0, r1) = CROP_ROWS;
    DepthMap {
        height: r1 - r0,
        width: grid.width,
        data: grid.data[r0 * grid.width..r1 * grid.width].to_vec(),
    }
}

/// Cropped ground truth of every test image of `root`, in list order.
pub fn read_ground_truth(root: &Path) -> Result<Vec<DepthMap>, DataError> {
    read_test_names(root)?
        .par_iter()
        .map(|name| {
            let path = root
                .join("Gridlaserdata")
                .join(format!("depth_sph_corr-{name}.mat"));
            read_grid_depth(&path).map(|grid| crop(&grid))
        })
        .collect()
}

fn make3d_errors(gt: &[f32], pred: &[f32]) -> Vec<f64> {
    let n = gt.len() as f64;
    let (mut sq, mut sq_log10, mut abs_rel, mut sq_rel) = (0.0, 0.0, 0.0, 0.0);
    for (&g, &p) in gt.iter().zip(pred) {
        let (g, p) = (f64::from(g), f64::from(p));
        let d = g - p;
        sq += d * d;
        sq_log10 += (g.log10() - p.log10()).powi(2);
        abs_rel += d.abs() / g;
        sq_rel += d * d / g;
    }
    vec![
        abs_rel / n,
        sq_rel / n,
        (sq / n).sqrt(),
        (sq_log10 / n).sqrt(),
    ]
}

/// Evaluates `pred_disps` (`[N, h, w]`) against cropped Make3D ground truth.
pub fn evaluate_make3d(gt: &[DepthMap], pred_disps: &Array) -> Result<EvalReport, EvalError> {
    let shape_error = || EvalError::PredictionShape {
        shape: pred_disps.shape.clone(),
        expected: gt.len(),
    };
    let [n, h, w] = pred_disps.shape[..] else {
        return Err(shape_error());
    };
    if n != gt.len() {
        return Err(shape_error());
    }
    let results: Vec<(Vec<f64>, f32)> = gt
        .par_iter()
        .enumerate()
        .map(|(i, gt)| {
            let depth: Vec<f32> = pred_disps.data[i * h * w..(i + 1) * h * w]
                .iter()
                .map(|d| 1.0 / d)
                .collect();
            let depth = resize_nearest(&depth, h, w, gt.height, gt.width);
            let (mut gt_valid, mut pred_valid) = (Vec::new(), Vec::new());
            for (&g, &p) in gt.data.iter().zip(&depth) {
                if g > 0.0 && g < MAX_DEPTH {
                    gt_valid.push(g);
                    pred_valid.push(p);
                }
            }
            if gt_valid.is_empty() {
                return Err(EvalError::NoValidPixels {
                    index: i,
                    line: i + 1,
                });
            }
            let ratio = scale_and_clamp(
                &gt_valid,
                &mut pred_valid,
                Scaling::default(),
                (f32::NEG_INFINITY, MAX_DEPTH),
            )
            .expect("median scaling is on");
            Ok((make3d_errors(&gt_valid, &pred_valid), ratio))
        })
        .collect::<Result<_, _>>()?;
    let per_image: Vec<Vec<f64>> = results.iter().map(|(e, _)| e.clone()).collect();
    let ratios: Vec<f32> = results.iter().map(|(_, r)| *r).collect();
    Ok(EvalReport::new(
        "make3d",
        &METRIC_NAMES,
        &per_image,
        &ratios,
    ))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn crop_takes_the_central_rows() {
        let grid = DepthMap {
            height: 55,
            width: 305,
            data: (0..55 * 305).map(|p| (p / 305) as f32).collect(),
        };
        let cropped = crop(&grid);
        assert_eq!((cropped.height, cropped.width), (21, 305));
        assert_eq!(cropped.data[0], 17.0);
        assert_eq!(cropped.data[20 * 305], 37.0);
    }

    #[test]
    fn perfect_prediction_at_another_resolution() {
        // Constant-per-block depth survives nearest resizing exactly.
        let gt = DepthMap {
            height: 21,
            width: 305,
            data: (0..21 * 305)
                .map(|p| 5.0 + (p % 305 / 61) as f32 * 10.0)
                .collect(),
        };
        let (h, w) = (42, 610);
        let disps: Vec<f32> = (0..h * w)
            .map(|p| 1.0 / (5.0 + (p % w / 122) as f32 * 10.0))
            .collect();
        let report = evaluate_make3d(&[gt], &Array::new(vec![1, h, w], disps)).unwrap();
        for (name, value) in &report.metrics {
            assert!(value.abs() < 1e-6, "{name} = {value}");
        }
    }
}
