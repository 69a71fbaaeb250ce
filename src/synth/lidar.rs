//! synth's LiDAR rig and its scans, with the faults of a real one: each unit's extrinsic
//! calibration off its nominal value (the first fault the paper names: the scans are taken from
//! the true pose and projected with the nominal one, so points land off the objects they hit,
//! most at depth edges), range noise that grows with range, and returns that drop out, more of
//! them far and on dark surfaces, as on 32-line sensors. The side units' view of what lies behind
//! an occluder from the camera's view is not a fault drawn here: it comes from where they sit, and
//! the occlusion filter of the data preparation is there to catch it.

use glam::{DMat3, DMat4, DVec3};
use serde::{Deserialize, Serialize};

use super::scene::Scene;
use super::{Pose, MAX_RANGE};
use crate::rng::Rng;

/// The faults synth's scans carry; every one is off at 0.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct LidarFaults {
    /// Standard deviation of each unit's rotation error about each of its axes (degrees), drawn
    /// once per unit and sequence.
    pub calib_deg: f64,
    /// Standard deviation of each unit's translation error along each axis (m), drawn likewise.
    pub calib_m: f64,
    /// Range noise, Gaussian with standard deviation `noise_m + noise_per_m * range` (m).
    pub noise_m: f64,
    pub noise_per_m: f64,
    /// Probability that a return is lost: `dropout` near, rising with (range / 80 m)^2 to four
    /// times that at 80 m on a white surface and seven times on a black one.
    pub dropout: f64,
}

impl LidarFaults {
    /// A rig as calibrated in the field, with 32-line units: 0.2 degrees and 2 cm of calibration
    /// error per axis (0.35 degrees and 3.5 cm in all, typical of a target-based calibration),
    /// 1.5 cm of range noise plus 0.05 % of the range (5.5 cm at 80 m, about a VLP-32C's
    /// datasheet accuracy), 5 % of returns lost near and 20-35 % at 80 m.
    pub const REAL: LidarFaults =
        LidarFaults { calib_deg: 0.2, calib_m: 0.02, noise_m: 0.015, noise_per_m: 5e-4, dropout: 0.05 };
    /// Perfect units: exact ranges at the nominal calibration, every return kept.
    pub const NONE: LidarFaults =
        LidarFaults { calib_deg: 0.0, calib_m: 0.0, noise_m: 0.0, noise_per_m: 0.0, dropout: 0.0 };

    /// These faults with only the calibration error kept.
    pub fn calibration_only(self) -> LidarFaults {
        LidarFaults { calib_deg: self.calib_deg, calib_m: self.calib_m, ..LidarFaults::NONE }
    }
    /// With only the range noise kept.
    pub fn noise_only(self) -> LidarFaults {
        LidarFaults { noise_m: self.noise_m, noise_per_m: self.noise_per_m, ..LidarFaults::NONE }
    }
    /// With only the dropout kept.
    pub fn dropout_only(self) -> LidarFaults {
        LidarFaults { dropout: self.dropout, ..LidarFaults::NONE }
    }

    /// The faults' settings in words, for `synth` and `bench prep`.
    pub fn describe(&self) -> String {
        if *self == LidarFaults::NONE {
            return "none (exact ranges, nominal calibration, no dropout)".into();
        }
        format!(
            "calibration error {} deg and {} m per axis, range noise {} m + {} x range, dropout {} near",
            self.calib_deg, self.calib_m, self.noise_m, self.noise_per_m, self.dropout
        )
    }

    /// Refuses a negative or non-finite setting, or a dropout of 1 or more.
    pub fn check(&self) -> anyhow::Result<()> {
        let all = [
            ("calibration rotation", self.calib_deg),
            ("calibration translation", self.calib_m),
            ("range noise", self.noise_m),
            ("range noise per metre", self.noise_per_m),
            ("dropout", self.dropout),
        ];
        for (what, v) in all {
            if !(v.is_finite() && v >= 0.0) {
                anyhow::bail!("synth: the LiDAR {what} {v} must be a finite number at least 0");
            }
        }
        if self.dropout >= 1.0 {
            anyhow::bail!("synth: the LiDAR dropout {} must be below 1", self.dropout);
        }
        Ok(())
    }
}

/// A LiDAR mounted on the camera rig: its name and nominal pose in the camera frame.
pub struct Lidar {
    pub name: &'static str,
    /// LiDAR frame -> camera frame (x forward, y left, z up -> x right, y down, z forward).
    pub t_cam_lidar: DMat4,
}

/// The paper's rig: three 32-line units, two side-mounted (yawed outward) and one on top.
pub fn rig_lidars() -> Vec<Lidar> {
    let unit = |name, t: DVec3, yaw_deg: f64| {
        // Axes of the LiDAR in camera coordinates before yaw: forward = +z, left = -x, up = -y.
        let base = DMat3::from_cols(DVec3::Z, -DVec3::X, -DVec3::Y);
        let rot = DMat3::from_rotation_y(-yaw_deg.to_radians()) * base;
        Lidar { name, t_cam_lidar: rigid(rot, t) }
    };
    vec![
        unit("lidar_left", DVec3::new(-0.75, 0.15, -0.1), 25.0),
        unit("lidar_top", DVec3::new(0.0, -0.45, -0.3), 0.0),
        unit("lidar_right", DVec3::new(0.75, 0.15, -0.1), -25.0),
    ]
}

/// The rigid transform x -> rot x + t.
fn rigid(rot: DMat3, t: DVec3) -> DMat4 {
    let mut m = DMat4::from_mat3(rot);
    m.w_axis = t.extend(1.0);
    m
}

/// One unit's calibration error, as drawn: rotation about the camera frame's x, y, z (degrees)
/// and translation (m); `synth.json` records it.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct CalibrationError {
    pub lidar: String,
    pub rotation_deg: [f64; 3],
    pub translation_m: [f64; 3],
}

impl CalibrationError {
    /// Draws each unit's error from `rng` (the same draws whatever the settings, scaled by them,
    /// so that a sequence's error at other settings points the same way).
    pub fn draw(lidars: &[Lidar], faults: &LidarFaults, rng: &mut Rng) -> Vec<CalibrationError> {
        lidars
            .iter()
            .map(|l| {
                let mut three = |s: f64| [rng.normal() * s, rng.normal() * s, rng.normal() * s];
                let rotation_deg = three(faults.calib_deg);
                let translation_m = three(faults.calib_m);
                CalibrationError { lidar: l.name.into(), rotation_deg, translation_m }
            })
            .collect()
    }

    /// The unit's true pose in the camera frame: its nominal one, rotated and moved by the error.
    pub fn true_pose(&self, nominal: &DMat4) -> DMat4 {
        let [a, b, c] = self.rotation_deg.map(f64::to_radians);
        let r = DMat3::from_rotation_z(c) * DMat3::from_rotation_y(b) * DMat3::from_rotation_x(a);
        let t = DVec3::from(self.translation_m);
        rigid(r, t) * *nominal
    }
}

/// One 32-line, 360-degree scan in the LiDAR's own frame, from its true pose `t_cam_lidar`:
/// elevation -25 .. +15 degrees, 0.4-degree azimuth steps, returns within 80 m, with the range
/// noise and dropout of `faults` drawn from `rng`.
pub(crate) fn scan(
    scene: &Scene,
    cam: &Pose,
    t_cam_lidar: &DMat4,
    faults: &LidarFaults,
    rng: &mut Rng,
) -> Vec<[f32; 4]> {
    let origin = cam.to_world(t_cam_lidar.w_axis.truncate());
    let mut pts = Vec::new();
    for line in 0..32 {
        let el = (-25.0 + 40.0 * line as f64 / 31.0).to_radians();
        for step in 0..900 {
            let az = (step as f64 * 0.4).to_radians();
            let dl = DVec3::new(el.cos() * az.cos(), el.cos() * az.sin(), el.sin());
            let dw = (cam.rot * t_cam_lidar.transform_vector3(dl)).normalize();
            let Some(h) = scene.trace(origin, dw, MAX_RANGE) else { continue };
            // Both draws are made for every hit, so one fault's setting leaves the other's draws
            // where they were.
            let (lost, noise) = (rng.uniform(), rng.normal());
            let reflect = h.albedo.element_sum() / 3.0;
            let far = (h.t / MAX_RANGE).powi(2);
            if lost < faults.dropout * (1.0 + far * (3.0 + 3.0 * (1.0 - reflect.clamp(0.0, 1.0)))) {
                continue;
            }
            let r = h.t + noise * (faults.noise_m + faults.noise_per_m * h.t);
            let p = dl * r;
            pts.push([p.x as f32, p.y as f32, p.z as f32, reflect as f32]);
        }
    }
    pts
}
