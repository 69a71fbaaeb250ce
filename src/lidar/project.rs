//! Points to a sparse depth map, as monodepth2's `generate_depth_map` (the usual KITTI reference):
//! project with P, u = round(u) - 1 and v = round(v) - 1 (MATLAB indexing, numpy's half-to-even
//! rounding), keep what lands in the image, nearest point per pixel, depth = (P X)[2].

use std::path::Path;

use anyhow::Result;
use glam::{DMat4, DVec4};

use crate::io::calib::Rig;

use crate::io::depth_files::DepthMap;

/// Which points take part.
#[derive(Clone, Copy, Debug)]
pub struct ProjectOptions {
    /// Keep points whose distance from their sensor is within [min_range, max_range] metres.
    pub min_range: f64,
    pub max_range: f64,
}

impl Default for ProjectOptions {
    fn default() -> ProjectOptions {
        ProjectOptions { min_range: 0.0, max_range: f64::INFINITY }
    }
}

/// What happened to the points, for the log and the tests.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct ProjectStats {
    pub points: usize,
    /// Behind the sensor (Velodyne x < 0) or the camera (depth <= 0).
    pub behind: usize,
    pub out_of_range: usize,
    pub outside_image: usize,
    /// Points that lost the z-buffer to a nearer one in the same pixel.
    pub hidden_in_pixel: usize,
    pub pixels: usize,
}

impl std::ops::AddAssign for ProjectStats {
    fn add_assign(&mut self, o: ProjectStats) {
        self.points += o.points;
        self.behind += o.behind;
        self.out_of_range += o.out_of_range;
        self.outside_image += o.outside_image;
        self.hidden_in_pixel += o.hidden_in_pixel;
        self.pixels = o.pixels;
    }
}

/// One sensor's points and its projection into the image: `proj` = P_rect x (sensor -> camera).
pub struct Cloud<'a> {
    pub points: &'a [[f32; 4]],
    pub proj: DMat4,
    /// Drop points behind the sensor (x < 0) first, as the KITTI reference does for its
    /// forward-facing Velodyne; a side-mounted rig LiDAR keeps them (the camera test remains).
    pub front_only: bool,
}

/// Projects every cloud into one w x h depth map with the nearest-point rule.
pub fn project(clouds: &[Cloud], width: usize, height: usize, opts: &ProjectOptions) -> (DepthMap, ProjectStats) {
    let mut depth = vec![0f32; width * height];
    let mut best = vec![f64::INFINITY; width * height];
    let mut s = ProjectStats::default();
    for c in clouds {
        for p in c.points {
            s.points += 1;
            let (x, y, z) = (p[0] as f64, p[1] as f64, p[2] as f64);
            if c.front_only && x < 0.0 {
                s.behind += 1;
                continue;
            }
            let range = (x * x + y * y + z * z).sqrt();
            if range < opts.min_range || range > opts.max_range {
                s.out_of_range += 1;
                continue;
            }
            let q = c.proj * DVec4::new(x, y, z, 1.0);
            if q.z <= 0.0 {
                s.behind += 1;
                continue;
            }
            let u = (q.x / q.z).round_ties_even() - 1.0;
            let v = (q.y / q.z).round_ties_even() - 1.0;
            if !(u >= 0.0 && v >= 0.0 && u < width as f64 && v < height as f64) {
                s.outside_image += 1;
                continue;
            }
            let i = v as usize * width + u as usize;
            if q.z < best[i] {
                if best[i].is_finite() {
                    s.hidden_in_pixel += 1;
                }
                best[i] = q.z;
                depth[i] = q.z as f32;
            } else {
                s.hidden_in_pixel += 1;
            }
        }
    }
    s.pixels = best.iter().filter(|b| b.is_finite()).count();
    (DepthMap { width, height, data: depth }, s)
}

/// One frame of a rig: every LiDAR's scan `<velodyne>/<name>/<frame>.bin` through its own
/// extrinsic into the rig's camera, merged with the nearest-point rule.
pub fn project_rig_frame(
    rig: &Rig,
    velodyne: &Path,
    frame: &str,
    opts: &ProjectOptions,
) -> Result<(DepthMap, ProjectStats)> {
    let scans: Vec<Vec<[f32; 4]>> = rig
        .lidars
        .iter()
        .map(|(name, _)| super::velodyne::read_bin(&velodyne.join(name).join(format!("{frame}.bin"))))
        .collect::<Result<_>>()?;
    Ok(project_rig_scans(rig, &scans, opts))
}

/// One frame of a rig from scans in memory (one per LiDAR of the rig, in its order).
pub fn project_rig_scans(rig: &Rig, scans: &[Vec<[f32; 4]>], opts: &ProjectOptions) -> (DepthMap, ProjectStats) {
    assert_eq!(rig.lidars.len(), scans.len(), "project_rig_scans: a scan per LiDAR of the rig");
    let clouds: Vec<Cloud> = rig
        .lidars
        .iter()
        .zip(scans)
        .map(|((_, t), pts)| Cloud { points: pts, proj: rig.cam.p_rect * *t, front_only: false })
        .collect();
    project(&clouds, rig.cam.width, rig.cam.height, opts)
}
