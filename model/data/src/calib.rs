//! KITTI calibration files (`calib_cam_to_cam.txt`, `calib_velo_to_cam.txt`) and the camera
//! intrinsics the loader derives from them.
//!
//! Each line is `key: values`. Like KITTI's devkit and Monodepth2's `read_calib_file`, values
//! that are not numbers (`calib_time: 09-Jan-2012 13:57:47`) are kept as text; asking for such a
//! key as numbers, or for a missing key, is an error naming the file and line.

use std::path::{Path, PathBuf};

use super::DataError;

/// The `key: value` lines of one calibration file.
#[derive(Clone, Debug)]
pub struct CalibFile {
    path: PathBuf,
    /// (key, raw value text, 1-based line number).
    entries: Vec<(String, String, usize)>,
}

impl CalibFile {
    /// Reads and parses `path`.
    pub fn read(path: &Path) -> Result<Self, DataError> {
        let bytes = super::read_file(path)?;
        let text = String::from_utf8(bytes).map_err(|_| DataError::Calib {
            path: path.to_path_buf(),
            line: None,
            message: "not UTF-8 text".into(),
        })?;
        Self::parse(&text, path)
    }

    /// Parses the text of a calibration file; `path` names it in errors.
    pub fn parse(text: &str, path: &Path) -> Result<Self, DataError> {
        let mut entries = Vec::new();
        for (i, line) in text.lines().enumerate() {
            if line.trim().is_empty() {
                continue;
            }
            let Some((key, value)) = line.split_once(':') else {
                return Err(DataError::Calib {
                    path: path.to_path_buf(),
                    line: Some(i + 1),
                    message: format!("expected `key: values`, found `{}`", line.trim()),
                });
            };
            entries.push((key.trim().to_string(), value.trim().to_string(), i + 1));
        }
        Ok(CalibFile {
            path: path.to_path_buf(),
            entries,
        })
    }

    /// The file these lines came from.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// The `expected` numbers of `key`.
    pub fn numbers(&self, key: &str, expected: usize) -> Result<Vec<f64>, DataError> {
        let Some((_, value, line)) = self.entries.iter().find(|(k, _, _)| k == key) else {
            return Err(DataError::Calib {
                path: self.path.clone(),
                line: None,
                message: format!("missing `{key}`"),
            });
        };
        let bad = |message: String| DataError::Calib {
            path: self.path.clone(),
            line: Some(*line),
            message,
        };
        let numbers = value
            .split_whitespace()
            .map(|v| {
                v.parse::<f64>()
                    .map_err(|_| bad(format!("`{key}`: `{v}` is not a number")))
            })
            .collect::<Result<Vec<_>, _>>()?;
        if numbers.len() != expected {
            return Err(bad(format!(
                "`{key}` has {} values, expected {expected}",
                numbers.len()
            )));
        }
        Ok(numbers)
    }
}

/// Formats `key: values` lines the way the readers here (and Python's `float`) parse them;
/// values print in Rust's shortest round-trip form, so reading them back is exact.
pub fn format_calib(text_lines: &[(&str, &str)], numeric: &[(String, Vec<f64>)]) -> String {
    let mut out = String::new();
    for (key, value) in text_lines {
        out.push_str(&format!("{key}: {value}\n"));
    }
    for (key, values) in numeric {
        let values: Vec<String> = values.iter().map(|v| format!("{v:e}")).collect();
        out.push_str(&format!("{key}: {}\n", values.join(" ")));
    }
    out
}

/// A 3x3 matrix, row-major.
pub type Mat3 = [[f64; 3]; 3];
/// A 3x4 matrix, row-major.
pub type Mat34 = [[f64; 4]; 3];

/// What the projections of one rectified colour camera need from `calib_cam_to_cam.txt`.
#[derive(Clone, Debug, PartialEq)]
pub struct CameraCalib {
    /// `P_rect_0X`: rectified camera-0 coordinates to pixels of camera X.
    pub p_rect: Mat34,
    /// `R_rect_00`: camera-0 coordinates to rectified camera-0 coordinates.
    pub r_rect_00: Mat3,
    /// `S_rect_0X`: the rectified image size (width, height).
    pub image_size: (u32, u32),
}

/// `<calib_dir>/calib_cam_to_cam.txt`.
pub fn cam_to_cam_path(calib_dir: &Path) -> PathBuf {
    calib_dir.join("calib_cam_to_cam.txt")
}

/// `<calib_dir>/calib_velo_to_cam.txt`.
pub fn velo_to_cam_path(calib_dir: &Path) -> PathBuf {
    calib_dir.join("calib_velo_to_cam.txt")
}

impl CameraCalib {
    /// Reads camera `camera` (2 or 3) from `<calib_dir>/calib_cam_to_cam.txt`.
    pub fn read(calib_dir: &Path, camera: u8) -> Result<Self, DataError> {
        let file = CalibFile::read(&cam_to_cam_path(calib_dir))?;
        let p = file.numbers(&format!("P_rect_0{camera}"), 12)?;
        let r = file.numbers("R_rect_00", 9)?;
        let size_key = format!("S_rect_0{camera}");
        let s = file.numbers(&size_key, 2)?;
        let image_size = (s[0], s[1]);
        if !(image_size.0 >= 1.0 && image_size.1 >= 1.0) {
            return Err(DataError::Calib {
                path: file.path().to_path_buf(),
                line: None,
                message: format!("`{size_key}` must be a positive image size"),
            });
        }
        Ok(CameraCalib {
            p_rect: [
                [p[0], p[1], p[2], p[3]],
                [p[4], p[5], p[6], p[7]],
                [p[8], p[9], p[10], p[11]],
            ],
            r_rect_00: [[r[0], r[1], r[2]], [r[3], r[4], r[5]], [r[6], r[7], r[8]]],
            image_size: (image_size.0 as u32, image_size.1 as u32),
        })
    }
}

/// `calib_velo_to_cam.txt`: velodyne coordinates to (unrectified) camera-0 coordinates.
#[derive(Clone, Debug, PartialEq)]
pub struct VeloToCam {
    /// `R`: rotation from velodyne to camera-0 coordinates.
    pub r: Mat3,
    /// `T`: translation from velodyne to camera-0 coordinates, in metres.
    pub t: [f64; 3],
}

impl VeloToCam {
    /// Reads `<calib_dir>/calib_velo_to_cam.txt`.
    pub fn read(calib_dir: &Path) -> Result<Self, DataError> {
        let file = CalibFile::read(&velo_to_cam_path(calib_dir))?;
        let r = file.numbers("R", 9)?;
        let t = file.numbers("T", 3)?;
        Ok(VeloToCam {
            r: [[r[0], r[1], r[2]], [r[3], r[4], r[5]], [r[6], r[7], r[8]]],
            t: [t[0], t[1], t[2]],
        })
    }
}

/// Pinhole intrinsics as fractions of the image width and height, so they scale to any
/// resized image (Monodepth2's convention: `K[0,:] *= W`, `K[1,:] *= H`).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct NormalizedIntrinsics {
    /// Focal length in x, as a fraction of the image width.
    pub fx: f64,
    /// Focal length in y, as a fraction of the image height.
    pub fy: f64,
    /// Principal point x, as a fraction of the image width.
    pub cx: f64,
    /// Principal point y, as a fraction of the image height.
    pub cy: f64,
}

impl NormalizedIntrinsics {
    /// Monodepth2's fixed KITTI intrinsics, `[[0.58, 0, 0.5], [0, 1.92, 0.5], [0, 0, 1]]`: the
    /// average over KITTI's days with the principal point moved to the image centre.
    pub const MONODEPTH2_KITTI: NormalizedIntrinsics = NormalizedIntrinsics {
        fx: 0.58,
        fy: 1.92,
        cx: 0.5,
        cy: 0.5,
    };

    /// The rectified camera's own intrinsics, normalised by its `S_rect` image size.
    pub fn from_calib(calib: &CameraCalib) -> Self {
        let (w, h) = (f64::from(calib.image_size.0), f64::from(calib.image_size.1));
        let p = &calib.p_rect;
        NormalizedIntrinsics {
            fx: p[0][0] / w,
            fy: p[1][1] / h,
            cx: p[0][2] / w,
            cy: p[1][2] / h,
        }
    }

    /// The 4x4 `K` (row-major) for an image of `width` x `height` pixels.
    pub fn k(&self, width: usize, height: usize) -> [f32; 16] {
        let (w, h) = (width as f64, height as f64);
        let (fx, fy, cx, cy) = (self.fx * w, self.fy * h, self.cx * w, self.cy * h);
        [
            fx as f32, 0.0, cx as f32, 0.0, //
            0.0, fy as f32, cy as f32, 0.0, //
            0.0, 0.0, 1.0, 0.0, //
            0.0, 0.0, 0.0, 1.0,
        ]
    }

    /// The exact inverse of [`Self::k`] (what Monodepth2 gets with `np.linalg.pinv`).
    pub fn k_inv(&self, width: usize, height: usize) -> [f32; 16] {
        inverse_intrinsics(&self.k(width, height))
    }
}

/// The inverse of a 4x4 pinhole intrinsics matrix `[[fx, s, cx, 0], [0, fy, cy, 0], [0, 0, 1, 0],
/// [0, 0, 0, 1]]` (row-major), in closed form.
pub fn inverse_intrinsics(k: &[f32; 16]) -> [f32; 16] {
    let (fx, s, cx, fy, cy) = (
        k[0] as f64,
        k[1] as f64,
        k[2] as f64,
        k[5] as f64,
        k[6] as f64,
    );
    let mut inv = [0f32; 16];
    inv[0] = (1.0 / fx) as f32;
    inv[1] = (-s / (fx * fy)) as f32;
    inv[2] = ((s * cy - cx * fy) / (fx * fy)) as f32;
    inv[5] = (1.0 / fy) as f32;
    inv[6] = (-cy / fy) as f32;
    inv[10] = 1.0;
    inv[15] = 1.0;
    inv
}

/// Where the loader takes intrinsics from.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
#[cfg_attr(feature = "clap", derive(clap::ValueEnum))]
pub enum IntrinsicsSource {
    /// [`NormalizedIntrinsics::MONODEPTH2_KITTI`] for every image (Monodepth2's behaviour).
    #[default]
    Monodepth2,
    /// `P_rect_02`/`P_rect_03` of the day's `calib_cam_to_cam.txt`.
    Calibration,
}

#[cfg(test)]
mod tests {
    use super::*;

    const KITTI_EXCERPT: &str = "calib_time: 09-Jan-2012 13:57:47\n\
        S_rect_02: 1.242000e+03 3.750000e+02\n\
        R_rect_00: 9.999239e-01 9.837760e-03 -7.445048e-03 -9.869795e-03 9.999421e-01 -4.278459e-03 7.402527e-03 4.351614e-03 9.999631e-01\n\
        P_rect_02: 7.215377e+02 0.000000e+00 6.095593e+02 4.485728e+01 0.000000e+00 7.215377e+02 1.728540e+02 2.163791e-01 0.000000e+00 0.000000e+00 1.000000e+00 2.745884e-03\n";

    #[test]
    fn reads_kitti_values_and_skips_text() {
        let file = CalibFile::parse(KITTI_EXCERPT, Path::new("c.txt")).unwrap();
        let p = file.numbers("P_rect_02", 12).unwrap();
        assert_eq!(p[0], 721.5377);
        assert_eq!(file.numbers("S_rect_02", 2).unwrap(), vec![1242.0, 375.0]);
        let err = file.numbers("calib_time", 2).unwrap_err().to_string();
        assert!(err.contains("c.txt:1"), "{err}");
        let err = file.numbers("P_rect_03", 12).unwrap_err().to_string();
        assert!(
            err.contains("c.txt") && err.contains("missing `P_rect_03`"),
            "{err}"
        );
        let err = file.numbers("S_rect_02", 3).unwrap_err().to_string();
        assert!(err.contains("c.txt:2") && err.contains("2 values"), "{err}");
    }

    #[test]
    fn monodepth2_k_and_inverse() {
        let k = NormalizedIntrinsics::MONODEPTH2_KITTI.k(640, 192);
        assert_eq!(k[0], (0.58f64 * 640.0) as f32);
        assert_eq!(k[5], (1.92f64 * 192.0) as f32);
        assert_eq!(k[2], 320.0);
        let inv = NormalizedIntrinsics::MONODEPTH2_KITTI.k_inv(640, 192);
        // K * K^-1 = I on the 3x3 block.
        for r in 0..3 {
            for c in 0..3 {
                let v: f32 = (0..3).map(|i| k[r * 4 + i] * inv[i * 4 + c]).sum();
                let expected = if r == c { 1.0 } else { 0.0 };
                assert!((v - expected).abs() < 1e-6, "({r},{c}) = {v}");
            }
        }
    }

    #[test]
    fn formatted_values_read_back_exactly() {
        let values = vec![721.5377, -0.1, 1e-9, 3.0];
        let text = format_calib(
            &[("calib_time", "now")],
            &[("X".to_string(), values.clone())],
        );
        let file = CalibFile::parse(&text, Path::new("x")).unwrap();
        assert_eq!(file.numbers("X", 4).unwrap(), values);
    }
}
