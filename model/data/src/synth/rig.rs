//! The synthetic car: a KITTI-like stereo rig with a velodyne, driving a smooth path.
//!
//! Frames follow KITTI's conventions. The rectified camera-0 frame is the rig's reference;
//! camera 2 (left colour) sits `CAM2_OFFSET` to its left and camera 3 (right colour) 0.54 m to
//! the right of camera 2, so `P_rect_0X = K [I | (t_X, 0, 0)]` with `t_X` the camera's offset
//! in metres times -1. The velodyne maps to unrectified camera 0 by `[R T]`, which `R_rect_00`
//! (a small rotation, as in KITTI) maps to the rectified frame.

use rand::Rng;

use super::linalg::{Mat3, Pose, Vec3};
use crate::calib::format_calib;
use crate::kitti::Side;

/// KITTI's stereo baseline between the colour cameras.
const BASELINE: f64 = 0.54;
/// `P_rect_02`'s translation over fx in KITTI (camera 2 is 6 cm left of camera 0).
const CAM2_OFFSET: f64 = 0.06;
/// KITTI's frame rate.
const FRAME_INTERVAL_S: f64 = 0.1;

/// KITTI 2011_09_26's rectified intrinsics at 1242 x 375.
const KITTI_SIZE: (f64, f64) = (1242.0, 375.0);
const KITTI_F: f64 = 721.5377;
const KITTI_C: (f64, f64) = (609.5593, 172.854);

#[derive(Clone, Debug)]
pub struct Rig {
    pub width: u32,
    pub height: u32,
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
    pub r_rect_00: Mat3,
    /// Velodyne to unrectified camera 0.
    pub velo_to_cam_r: Mat3,
    pub velo_to_cam_t: Vec3,
}

impl Rig {
    /// KITTI's intrinsics scaled to `width` x `height`, and KITTI-like extrinsics.
    pub fn kitti_like(width: u32, height: u32) -> Self {
        let (sx, sy) = (
            f64::from(width) / KITTI_SIZE.0,
            f64::from(height) / KITTI_SIZE.1,
        );
        let deg = std::f64::consts::PI / 180.0;
        // Velodyne axes (forward, left, up) to camera axes (right, down, forward), then a
        // slight misalignment, as a real mounting has.
        let axes = Mat3([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]]);
        Rig {
            width,
            height,
            fx: KITTI_F * sx,
            fy: KITTI_F * sy,
            cx: KITTI_C.0 * sx,
            cy: KITTI_C.1 * sy,
            r_rect_00: Mat3::rot_y(0.4 * deg)
                .mul(&Mat3::rot_x(-0.25 * deg))
                .mul(&Mat3::rot_z(0.55 * deg)),
            velo_to_cam_r: Mat3::rot_x(0.3 * deg)
                .mul(&Mat3::rot_y(-0.2 * deg))
                .mul(&axes),
            velo_to_cam_t: Vec3::new(-0.004, -0.076, -0.272),
        }
    }

    /// Camera X's x offset in the rectified camera-0 frame, as `P_rect_0X[0][3] / fx`.
    fn translation(camera: u8) -> f64 {
        match camera {
            0 => 0.0,
            1 => -BASELINE,
            2 => CAM2_OFFSET,
            3 => CAM2_OFFSET - BASELINE,
            _ => unreachable!("KITTI has cameras 0-3"),
        }
    }

    /// The pose of camera `side` (rectified), given the rectified camera-0 pose.
    pub fn camera_pose(&self, cam0: &Pose, side: Side) -> Pose {
        let offset = Vec3::new(-Self::translation(side.camera()), 0.0, 0.0);
        Pose {
            rotation: cam0.rotation,
            origin: cam0.apply(offset),
        }
    }

    /// The velodyne's pose: rectified camera 0 from velodyne is `R_rect_00 [R T]`.
    pub fn velodyne_pose(&self, cam0: &Pose) -> Pose {
        let rect_from_velo = self.r_rect_00.mul(&self.velo_to_cam_r);
        Pose {
            rotation: cam0.rotation.mul(&rect_from_velo),
            origin: cam0.apply(self.r_rect_00.mul_vec(self.velo_to_cam_t)),
        }
    }

    /// `calib_cam_to_cam.txt` (the entries KITTI's readers use).
    pub fn cam_to_cam_text(&self) -> String {
        let mut numeric = Vec::new();
        for camera in 0..4u8 {
            let t = Self::translation(camera);
            numeric.push((
                format!("S_rect_0{camera}"),
                vec![f64::from(self.width), f64::from(self.height)],
            ));
            numeric.push((format!("R_rect_0{camera}"), self.r_rect_00.flat()));
            numeric.push((
                format!("P_rect_0{camera}"),
                vec![
                    self.fx,
                    0.0,
                    self.cx,
                    self.fx * t,
                    0.0,
                    self.fy,
                    self.cy,
                    0.0,
                    0.0,
                    0.0,
                    1.0,
                    0.0,
                ],
            ));
        }
        format_calib(&[("calib_time", "synthetic")], &numeric)
    }

    /// `calib_velo_to_cam.txt`.
    pub fn velo_to_cam_text(&self) -> String {
        format_calib(
            &[("calib_time", "synthetic")],
            &[
                ("R".to_string(), self.velo_to_cam_r.flat()),
                ("T".to_string(), self.velo_to_cam_t.to_array().to_vec()),
            ],
        )
    }
}

/// A smooth drive: constant speed along +z, a slow lateral weave with the heading following
/// it, and a slight pitch oscillation.
#[derive(Clone, Debug)]
pub struct Trajectory {
    speed: f64,
    weave_amplitude: f64,
    weave_period: f64,
    weave_phase: f64,
    pitch_amplitude: f64,
    pitch_period: f64,
}

impl Trajectory {
    pub fn sample(rng: &mut impl Rng) -> Self {
        Trajectory {
            speed: rng.random_range(6.0..12.0),
            weave_amplitude: rng.random_range(0.3..1.0),
            weave_period: rng.random_range(6.0..12.0),
            weave_phase: rng.random_range(0.0..std::f64::consts::TAU),
            pitch_amplitude: rng.random_range(0.2..0.6_f64).to_radians(),
            pitch_period: rng.random_range(1.5..3.0),
        }
    }

    /// Distance driven by `frame`.
    pub fn distance(&self, frame: u32) -> f64 {
        self.speed * f64::from(frame) * FRAME_INTERVAL_S
    }

    /// The rectified camera-0 pose at `frame`.
    pub fn pose(&self, frame: u32) -> Pose {
        let tau = std::f64::consts::TAU;
        let t = f64::from(frame) * FRAME_INTERVAL_S;
        let w = tau / self.weave_period;
        let x = self.weave_amplitude * ((w * t + self.weave_phase).sin() - self.weave_phase.sin());
        let dx_dt = self.weave_amplitude * w * (w * t + self.weave_phase).cos();
        let yaw = dx_dt.atan2(self.speed);
        let pitch = self.pitch_amplitude * (tau * t / self.pitch_period).sin();
        Pose {
            rotation: Mat3::rot_y(yaw).mul(&Mat3::rot_x(pitch)),
            origin: Vec3::new(x, 0.0, self.speed * t),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::calib::CalibFile;
    use std::path::Path;

    #[test]
    fn calibration_text_reads_back() {
        let rig = Rig::kitti_like(1242, 375);
        let file = CalibFile::parse(&rig.cam_to_cam_text(), Path::new("c")).unwrap();
        let p2 = file.numbers("P_rect_02", 12).unwrap();
        let p3 = file.numbers("P_rect_03", 12).unwrap();
        assert_eq!(p2[0], KITTI_F);
        assert!(((p2[3] - p3[3]) / p2[0] - BASELINE).abs() < 1e-12);
        let velo = CalibFile::parse(&rig.velo_to_cam_text(), Path::new("v")).unwrap();
        assert_eq!(velo.numbers("T", 3).unwrap(), vec![-0.004, -0.076, -0.272]);
    }

    #[test]
    fn cameras_are_a_baseline_apart() {
        let rig = Rig::kitti_like(64, 24);
        let cam0 = Pose {
            rotation: Mat3::rot_y(0.3),
            origin: Vec3::new(1.0, 0.0, 5.0),
        };
        let left = rig.camera_pose(&cam0, Side::Left).origin;
        let right = rig.camera_pose(&cam0, Side::Right).origin;
        assert!(((right - left).length() - BASELINE).abs() < 1e-12);
        // The right camera lies along the rig's +x axis from the left one.
        let axis = cam0.rotation.mul_vec(Vec3::new(1.0, 0.0, 0.0));
        assert!(((right - left).dot(axis) - BASELINE).abs() < 1e-12);
    }
}
