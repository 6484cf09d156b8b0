//! Ground-truth depth for evaluation: Monodepth2's `export_gt_depth.py`.
//!
//! - `eigen`: velodyne scans projected into the image (`generate_depth_map` of Monodepth2's
//!   `kitti_utils.py`, reproduced exactly, quirks included).
//! - `eigen_benchmark`: KITTI's improved depth maps, 16-bit PNGs holding depth x 256 (0 = none).
//!
//! The result is written as one `.npz` holding one `H x W` float32 array per split line, named
//! by its 0-based position in the split (`000000`, `000001`, ...): one file like Monodepth2's
//! `gt_depths.npz`, but readable without pickle, with KITTI's per-day image sizes.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use rayon::prelude::*;

use super::DataError;
use super::calib::{CameraCalib, VeloToCam};
use super::image_io::{read_u16_png, write_u16_png};
use super::kitti::{KittiRaw, SplitEntry};
use super::npy::{Array, NpzReader, write_npz};

/// A depth map in metres, row-major; 0 where there is no measurement.
#[derive(Clone, Debug, PartialEq)]
pub struct DepthMap {
    /// Rows, in pixels.
    pub height: usize,
    /// Columns, in pixels.
    pub width: usize,
    /// `height * width` depths, in metres.
    pub data: Vec<f32>,
}

impl DepthMap {
    /// A map of `height` x `width` pixels without any measurement.
    pub fn zeros(height: usize, width: usize) -> Self {
        DepthMap {
            height,
            width,
            data: vec![0.0; height * width],
        }
    }
}

/// What a projected velodyne point stores as its depth.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
#[cfg_attr(feature = "clap", derive(clap::ValueEnum))]
pub enum VelodyneDepth {
    /// The point's forward coordinate in velodyne space (`vel_depth=True`): what Monodepth2's
    /// `export_gt_depth.py` uses for the Eigen split, so published numbers are comparable.
    #[default]
    Forward,
    /// The point's z in the rectified camera (`vel_depth=False`): the camera's true depth.
    CameraZ,
}

/// Reads a KITTI velodyne scan: float32 (x, y, z, reflectance) a point, in velodyne
/// coordinates (x forward, y left, z up).
pub fn read_velodyne(path: &Path) -> Result<Vec<[f32; 4]>, DataError> {
    let bytes = super::read_file(path)?;
    if bytes.len() % 16 != 0 {
        return Err(DataError::format(
            path,
            format!(
                "a velodyne scan is a multiple of 16 bytes (4 float32 a point), this one is {} bytes",
                bytes.len()
            ),
        ));
    }
    Ok(bytes
        .chunks_exact(16)
        .map(|p| {
            let f = |i: usize| f32::from_le_bytes([p[i], p[i + 1], p[i + 2], p[i + 3]]);
            [f(0), f(4), f(8), f(12)]
        })
        .collect())
}

/// Writes a velodyne scan in the format [`read_velodyne`] reads (what `synth` produces).
pub fn write_velodyne(path: &Path, points: &[[f32; 4]]) -> Result<(), DataError> {
    let bytes: Vec<u8> = points
        .iter()
        .flat_map(|p| p.iter().flat_map(|v| v.to_le_bytes()))
        .collect();
    super::write_file(path, &bytes)
}

/// `P_rect_0X * R_rect_00 * [R T]`: velodyne coordinates to homogeneous pixels.
fn velodyne_to_image(velo: &VeloToCam, cam: &CameraCalib) -> [[f64; 4]; 3] {
    let mut rect_from_velo = [[0.0f64; 4]; 4];
    // `R_rect_00` has three rows, so the zip fills rows 0..3; the fourth is [0, 0, 0, 1].
    for (row, r_rect) in rect_from_velo.iter_mut().zip(&cam.r_rect_00) {
        for (c, v) in row.iter_mut().take(3).enumerate() {
            *v = (0..3).map(|i| r_rect[i] * velo.r[i][c]).sum();
        }
        row[3] = (0..3).map(|i| r_rect[i] * velo.t[i]).sum();
    }
    rect_from_velo[3][3] = 1.0;
    let mut out = [[0.0f64; 4]; 3];
    for (r, row) in out.iter_mut().enumerate() {
        for (c, v) in row.iter_mut().enumerate() {
            *v = (0..4)
                .map(|i| cam.p_rect[r][i] * rect_from_velo[i][c])
                .sum();
        }
    }
    out
}

/// Monodepth2's `generate_depth_map` on loaded data. Points behind the velodyne (x < 0) are
/// dropped; the rest project to `round(u) - 1, round(v) - 1` (NumPy's round-half-to-even; the
/// `- 1` reproduces KITTI's MATLAB devkit). Where several points land on one pixel the nearest
/// is kept, with Monodepth2's duplicate grouping (`sub2ind` with `n - 1` columns, which also
/// groups the last pixel of a row with the first of the next) reproduced so the maps are
/// identical to its `gt_depths.npz`.
pub fn project_velodyne(
    points: &[[f32; 4]],
    velo: &VeloToCam,
    cam: &CameraCalib,
    depth_kind: VelodyneDepth,
) -> DepthMap {
    let p = velodyne_to_image(velo, cam);
    let (width, height) = (cam.image_size.0 as usize, cam.image_size.1 as usize);
    let mut depth = DepthMap::zeros(height, width);
    // Per Monodepth2 duplicate key: (pixel of its first point, nearest depth, point count).
    let mut groups: HashMap<i64, (usize, f64, usize)> = HashMap::new();
    for point in points.iter().filter(|pt| pt[0] >= 0.0) {
        let x = [
            f64::from(point[0]),
            f64::from(point[1]),
            f64::from(point[2]),
            1.0,
        ];
        let proj = p.map(|row| (0..4).map(|i| row[i] * x[i]).sum::<f64>());
        let u = (proj[0] / proj[2]).round_ties_even() - 1.0;
        let v = (proj[1] / proj[2]).round_ties_even() - 1.0;
        if !(u >= 0.0 && v >= 0.0 && u < width as f64 && v < height as f64) {
            continue;
        }
        let z = match depth_kind {
            VelodyneDepth::Forward => x[0],
            VelodyneDepth::CameraZ => proj[2],
        };
        let (col, row) = (u as usize, v as usize);
        let pixel = row * width + col;
        depth.data[pixel] = z as f32;
        let key = (row * (width - 1) + col) as i64 - 1;
        let group = groups.entry(key).or_insert((pixel, z, 0));
        group.1 = group.1.min(z);
        group.2 += 1;
    }
    for (pixel, nearest, count) in groups.into_values() {
        if count > 1 {
            depth.data[pixel] = nearest as f32;
        }
    }
    for d in &mut depth.data {
        if *d < 0.0 {
            *d = 0.0;
        }
    }
    depth
}

/// Projects the scan `velodyne_path` into camera `camera` with the calibration in `calib_dir`.
pub fn generate_depth_map(
    calib_dir: &Path,
    velodyne_path: &Path,
    camera: u8,
    depth_kind: VelodyneDepth,
) -> Result<DepthMap, DataError> {
    let cam = CameraCalib::read(calib_dir, camera)?;
    let velo = VeloToCam::read(calib_dir)?;
    let points = read_velodyne(velodyne_path)?;
    Ok(project_velodyne(&points, &velo, &cam, depth_kind))
}

/// Reads a KITTI depth PNG (uint16, depth x 256, 0 = no measurement).
pub fn read_depth_png(path: &Path) -> Result<DepthMap, DataError> {
    let (width, height, values) = read_u16_png(path)?;
    Ok(DepthMap {
        height: height as usize,
        width: width as usize,
        data: values.into_iter().map(|v| f32::from(v) / 256.0).collect(),
    })
}

/// Writes a depth map in KITTI's PNG format; depths that do not fit (<= 0, or beyond 255.99 m)
/// are written as 0, "no measurement".
pub fn write_depth_png(path: &Path, depth: &DepthMap) -> Result<(), DataError> {
    let values = depth
        .data
        .iter()
        .map(|&d| {
            let scaled = (f64::from(d) * 256.0).round();
            if scaled >= 1.0 && scaled <= f64::from(u16::MAX) {
                scaled as u16
            } else {
                0
            }
        })
        .collect();
    write_u16_png(path, depth.width as u32, depth.height as u32, values)
}

/// Where ground truth comes from.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum GroundTruthSource {
    /// Projected velodyne scans (the Eigen split).
    Velodyne(VelodyneDepth),
    /// KITTI's improved depth maps (the eigen_benchmark split).
    Improved,
}

/// Ground truth for every entry, in split order, in the camera of its side (Monodepth2 always
/// uses camera 2; the Eigen test lines are all `l`, where the two agree); `progress` is called
/// once per entry.
pub fn export_ground_truth(
    raw: &KittiRaw,
    entries: &[SplitEntry],
    source: GroundTruthSource,
    progress: &(dyn Fn() + Sync),
) -> Result<Vec<DepthMap>, DataError> {
    entries
        .par_iter()
        .map(|entry| {
            let depth = match source {
                GroundTruthSource::Velodyne(kind) => generate_depth_map(
                    &raw.calib_dir(entry),
                    &raw.velodyne_path(&entry.folder, entry.frame),
                    entry.side.camera(),
                    kind,
                ),
                GroundTruthSource::Improved => {
                    read_depth_png(&raw.improved_depth_path(&entry.folder, entry.frame, entry.side))
                }
            };
            progress();
            depth
        })
        .collect()
}

fn entry_name(index: usize) -> String {
    format!("{index:06}")
}

/// Writes ground truth as an `.npz` of `H x W` float32 arrays named `000000`, `000001`, ...
pub fn write_ground_truth(path: &Path, depths: &[DepthMap]) -> Result<(), DataError> {
    let arrays: Vec<Array> = depths
        .iter()
        .map(|d| Array::new(vec![d.height, d.width], d.data.clone()))
        .collect();
    write_npz(
        path,
        arrays.iter().enumerate().map(|(i, a)| (entry_name(i), a)),
    )
}

/// Reads what [`write_ground_truth`] wrote, in split order.
pub fn read_ground_truth(path: &Path) -> Result<Vec<DepthMap>, DataError> {
    let mut file = GroundTruthFile::open(path)?;
    (0..file.len()).map(|i| file.depth(i)).collect()
}

/// A ground-truth file of [`write_ground_truth`], open, whose maps are read one at a time
/// (a worker validating its share reads only that share).
pub struct GroundTruthFile {
    npz: NpzReader,
    path: PathBuf,
}

impl GroundTruthFile {
    /// Opens `path`.
    pub fn open(path: &Path) -> Result<Self, DataError> {
        Ok(GroundTruthFile {
            npz: NpzReader::open(path)?,
            path: path.to_path_buf(),
        })
    }

    /// Number of maps: the split's number of lines.
    pub fn len(&self) -> usize {
        self.npz.len()
    }

    /// Whether the file holds no map.
    pub fn is_empty(&self) -> bool {
        self.npz.is_empty()
    }

    /// The map of split line `index` (0-based).
    pub fn depth(&mut self, index: usize) -> Result<DepthMap, DataError> {
        let (name, array) = self.npz.by_index(index)?;
        let path = &self.path;
        if name != entry_name(index) {
            return Err(DataError::format(
                path,
                format!(
                    "entry {index} is named `{name}`, expected `{}`",
                    entry_name(index)
                ),
            ));
        }
        let [height, width] = array.shape[..] else {
            return Err(DataError::format(
                path,
                format!("entry `{name}` has shape {:?}, expected H x W", array.shape),
            ));
        };
        Ok(DepthMap {
            height,
            width,
            data: array.data,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn identity_calib(width: u32, height: u32) -> (VeloToCam, CameraCalib) {
        // Velodyne axes (forward, left, up) to camera axes (right, down, forward).
        let velo = VeloToCam {
            r: [[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]],
            t: [0.0, 0.0, 0.0],
        };
        let cam = CameraCalib {
            p_rect: [
                [10.0, 0.0, 4.0, 0.0],
                [0.0, 10.0, 3.0, 0.0],
                [0.0, 0.0, 1.0, 0.0],
            ],
            r_rect_00: [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
            image_size: (width, height),
        };
        (velo, cam)
    }

    #[test]
    fn projection_keeps_nearest_and_shifts_by_one() {
        let (velo, cam) = identity_calib(8, 6);
        // Both project to pixel (u, v) = (4 + 10 * 0 / z, 3) = (4, 3) -> stored at (3, 2).
        let points = [
            [5.0, 0.0, 0.0, 0.3],
            [2.0, 0.0, 0.0, 0.3],
            [-1.0, 0.0, 0.0, 1.0],
        ];
        let depth = project_velodyne(&points, &velo, &cam, VelodyneDepth::CameraZ);
        assert_eq!(depth.data[2 * 8 + 3], 2.0);
        assert_eq!(depth.data.iter().filter(|&&d| d > 0.0).count(), 1);
    }

    #[test]
    fn rounding_is_half_to_even() {
        let (velo, cam) = identity_calib(8, 6);
        // u = 4 + 10 * (-y) / x: y = -0.25, x = 1 gives u = 6.5 -> rounds to 6 -> column 5.
        let depth = project_velodyne(
            &[[1.0, -0.25, 0.0, 0.0]],
            &velo,
            &cam,
            VelodyneDepth::Forward,
        );
        assert_eq!(depth.data[2 * 8 + 5], 1.0);
    }

    #[test]
    fn bad_velodyne_size_names_the_file() {
        let dir = std::env::temp_dir().join(format!("monodist-gt-{}", std::process::id()));
        let path = dir.join("0000000000.bin");
        crate::write_file(&path, &[0u8; 20]).unwrap();
        let err = read_velodyne(&path).unwrap_err().to_string();
        assert!(
            err.contains("0000000000.bin") && err.contains("20 bytes"),
            "{err}"
        );
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn depth_png_round_trip() {
        let dir = std::env::temp_dir().join(format!("monodist-gt-png-{}", std::process::id()));
        let path = dir.join("d.png");
        let depth = DepthMap {
            height: 1,
            width: 4,
            data: vec![0.0, 1.5, 300.0, 12.25],
        };
        write_depth_png(&path, &depth).unwrap();
        assert_eq!(
            read_depth_png(&path).unwrap().data,
            vec![0.0, 1.5, 0.0, 12.25]
        );
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
