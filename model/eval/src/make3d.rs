//! Make3D evaluation, by either protocol ([`Make3dProtocol`]) on Make3D's test set as
//! downloaded: `<root>/Test134/img-<name>.jpg` and `<root>/Gridlaserdata/depth_sph_corr-
//! <name>.mat`, whose `Position3DGrid` (55 x 305 x 4) holds the depth in metres in channel 4.
//! The names come from `<root>/make3d_test_files.txt` (`img-<name>.jpg` a line, Monodepth2's
//! list) where there is one, else from the images in `Test134/`.
//!
//! Monodepth2's (nianticlabs/monodepth2 issue #89): the network sees the 2:1 centre crop of
//! each image; the ground truth is cropped to its central 21 rows to match; predicted
//! disparities (any size) are inverted, resized to 21 x 305 with nearest-neighbour sampling,
//! masked to 0 < gt < 70 m, median-scaled, clamped at 70 m, and scored by abs_rel, sq_rel,
//! rmse and the RMS of log10 differences.
//!
//! The SRD authors' (`evaluate_depth_make3d.py`): the network sees each whole image; the whole
//! grid is the ground truth; predicted disparities are resized to it bilinearly and inverted,
//! every pixel with gt > 0 is scored, median-scaled and clamped to 1e-3..80 m, by KITTI's
//! seven metrics. That is what the KITTI benchmark protocol computes ([`evaluate_kitti`]).

use std::path::Path;

use rayon::prelude::*;

use super::{
    EvalError, EvalReport, KittiProtocol, Scaling, evaluate_kitti, resize_nearest, scale_and_clamp,
};
use crate::predict::{PredictError, planar_input};
use data::DataError;
use data::gt::DepthMap;
use data::image_io::read_rgb;
use data::npy::Array;

/// Make3D depths are capped at 70 m.
pub const MAX_DEPTH: f32 = 70.0;
/// `Position3DGrid` is 55 x 305; the evaluated rows are `(55 - 21) / 2 .. (55 + 21) / 2`.
const GRID_SIZE: (usize, usize) = (55, 305);
const CROP_ROWS: (usize, usize) = (17, 38);

/// Monodepth2's Make3D metrics, in report order.
pub const METRIC_NAMES: [&str; 4] = ["abs_rel", "sq_rel", "rmse", "rmse_log10"];

/// Whose Make3D evaluation (see the module's docs).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Make3dProtocol {
    /// Monodepth2's issue #89: centre crops, depths below 70 m, four metrics.
    Monodepth2,
    /// The SRD authors' `evaluate_depth_make3d.py`: whole images and grids, 1e-3..80 m,
    /// KITTI's seven metrics.
    Authors,
}

impl Make3dProtocol {
    /// The name reports carry.
    pub fn name(self) -> &'static str {
        match self {
            Make3dProtocol::Monodepth2 => "make3d",
            Make3dProtocol::Authors => "make3d_authors",
        }
    }
}

/// The test image names: `<root>/make3d_test_files.txt`'s where it exists, else those of
/// `<root>/Test134/img-*.jpg`, sorted.
pub fn read_test_names(root: &Path) -> Result<Vec<String>, DataError> {
    let name = |l: &str| {
        let l = l.strip_prefix("img-").unwrap_or(l);
        l.strip_suffix(".jpg").unwrap_or(l).to_string()
    };
    let path = root.join("make3d_test_files.txt");
    if path.is_file() {
        let text = std::fs::read_to_string(&path).map_err(|e| DataError::io(&path, e))?;
        return Ok(text
            .lines()
            .map(str::trim)
            .filter(|l| !l.is_empty())
            .map(name)
            .collect());
    }
    let images = root.join("Test134");
    let listing = std::fs::read_dir(&images).map_err(|e| DataError::io(&images, e))?;
    let mut names: Vec<String> = listing
        .flatten()
        .filter_map(|entry| entry.file_name().into_string().ok())
        .filter(|file| file.starts_with("img-") && file.ends_with(".jpg"))
        .map(|file| name(&file))
        .collect();
    if names.is_empty() {
        return Err(DataError::format(
            &images,
            "no img-*.jpg: the Make3D root holds Test134/ and Gridlaserdata/ as downloaded",
        ));
    }
    names.sort();
    Ok(names)
}

/// Test image `name` of `root`.
pub fn image_path(root: &Path, name: &str) -> std::path::PathBuf {
    root.join("Test134").join(format!("img-{name}.jpg"))
}

/// The network input for a Make3D test image under `protocol`: planar `[3, height, width]` in
/// [0, 1], resized as the KITTI loader resizes (Lanczos) from the whole image (the authors')
/// or its 2:1 centre crop (Monodepth2's: the full width, half as high, centred).
pub fn load_input(
    path: &Path,
    protocol: Make3dProtocol,
    (height, width): (usize, usize),
) -> Result<Vec<f32>, PredictError> {
    let mut image = read_rgb(path)?;
    if protocol == Make3dProtocol::Monodepth2 {
        let (w, h) = image.dimensions();
        let rows = (w / 2).min(h);
        image = image::imageops::crop_imm(&image, 0, (h - rows) / 2, w, rows).to_image();
    }
    Ok(planar_input(&image, height, width))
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

/// The ground truth of every test image of `root`, in list order: cropped for Monodepth2's
/// protocol, whole for the authors'.
pub fn read_ground_truth(
    root: &Path,
    protocol: Make3dProtocol,
) -> Result<Vec<DepthMap>, DataError> {
    read_test_names(root)?
        .par_iter()
        .map(|name| {
            let path = root
                .join("Gridlaserdata")
                .join(format!("depth_sph_corr-{name}.mat"));
            let grid = read_grid_depth(&path)?;
            Ok(match protocol {
                Make3dProtocol::Monodepth2 => crop(&grid),
                Make3dProtocol::Authors => grid,
            })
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

/// Evaluates `pred_disps` (`[N, h, w]`) against Make3D ground truth read for `protocol`.
pub fn evaluate_make3d(
    gt: &[DepthMap],
    pred_disps: &Array,
    protocol: Make3dProtocol,
) -> Result<EvalReport, EvalError> {
    match protocol {
        Make3dProtocol::Monodepth2 => evaluate_monodepth2(gt, pred_disps),
        Make3dProtocol::Authors => {
            let lines: Vec<usize> = (1..=gt.len()).collect();
            let benchmark = KittiProtocol::EigenBenchmark;
            let report = evaluate_kitti(gt, pred_disps, &lines, benchmark, Scaling::default())?;
            Ok(EvalReport {
                protocol: protocol.name(),
                ..report
            })
        }
    }
}

/// Monodepth2's protocol on cropped ground truth.
fn evaluate_monodepth2(gt: &[DepthMap], pred_disps: &Array) -> Result<EvalReport, EvalError> {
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
        Make3dProtocol::Monodepth2.name(),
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
    fn the_authors_protocol_scores_every_depth_of_the_whole_grid_by_kittis_metrics() {
        // A pixel without depth is left out; one at 100 m counts (no 70 m cap).
        let gt = DepthMap {
            height: 2,
            width: 2,
            data: vec![10.0, 10.0, 0.0, 100.0],
        };
        // 20 m everywhere, median-scaled by 10 / 20 to 10 m.
        let pred = Array::new(vec![1, 1, 1], vec![1.0 / 20.0]);
        let report = evaluate_make3d(&[gt], &pred, Make3dProtocol::Authors).unwrap();
        assert_eq!(
            (report.protocol, report.images, report.metrics.len()),
            ("make3d_authors", 1, 7)
        );
        let metric = |name| report.metric(name).unwrap();
        assert!((metric("abs_rel") - 0.9 / 3.0).abs() < 1e-6);
        assert!((metric("rmse") - 2700f64.sqrt()).abs() < 1e-4);
        assert!((metric("a1") - 2.0 / 3.0).abs() < 1e-9);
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
        let pred = Array::new(vec![1, h, w], disps);
        let report = evaluate_make3d(&[gt], &pred, Make3dProtocol::Monodepth2).unwrap();
        for (name, value) in &report.metrics {
            assert!(value.abs() < 1e-6, "{name} = {value}");
        }
    }
}
