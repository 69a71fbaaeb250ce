//! Calibration files: KITTI raw's `calib_cam_to_cam.txt` and `calib_velo_to_cam.txt`, and odgpu's
//! rig file for one camera and several LiDARs, all in KITTI's `KEY: values` text form.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use glam::{DMat3, DMat4, DVec3, DVec4};

/// The numeric entries of a `KEY: values` file (lines whose values are not all numbers, such
/// as `calib_time: 09-Jan-2012 13:57:47`, are kept out).
pub struct KeyValues {
    pub file: PathBuf,
    pub entries: BTreeMap<String, Vec<f64>>,
}

impl KeyValues {
    pub fn read(path: &Path) -> Result<KeyValues> {
        let text = std::fs::read_to_string(path).with_context(|| format!("cannot read {}", path.display()))?;
        KeyValues::parse(&text, path)
    }

    pub fn parse(text: &str, file: &Path) -> Result<KeyValues> {
        let mut entries = BTreeMap::new();
        for line in text.lines() {
            let line = line.trim();
            if line.is_empty() || line.starts_with('#') {
                continue;
            }
            // Split on the first ':' only (calib_time's value has more).
            let Some((key, values)) = line.split_once(':') else { continue };
            let parsed: Option<Vec<f64>> = values.split_whitespace().map(|v| v.parse::<f64>().ok()).collect();
            if let Some(v) = parsed.filter(|v| !v.is_empty()) {
                entries.insert(key.trim().to_string(), v);
            }
        }
        Ok(KeyValues { file: file.to_path_buf(), entries })
    }

    /// The values of `key`, which must number `n`.
    pub fn get(&self, key: &str, n: usize) -> Result<&[f64]> {
        let v = self
            .entries
            .get(key)
            .with_context(|| format!("{}: no {key} (the keys present: {})", self.file.display(), self.keys()))?;
        if v.len() != n {
            bail!("{}: {key} has {} values, expected {n}", self.file.display(), v.len());
        }
        Ok(v)
    }

    fn keys(&self) -> String {
        let k: Vec<&str> = self.entries.keys().map(|s| s.as_str()).take(16).collect();
        if k.is_empty() {
            "none".into()
        } else {
            k.join(", ")
        }
    }

    /// The focal length of camera 2 and the stereo baseline of cameras 2 and 3 of a KITTI
    /// calib_cam_to_cam.txt: B = |P2[0,3] / -f - P3[0,3] / -f| (0.532725 m for 2011_09_26).
    pub fn focal_baseline(&self) -> Result<(f64, f64)> {
        let (p2, p3) = (self.mat3x4("P_rect_02")?, self.mat3x4("P_rect_03")?);
        let f = p2.x_axis.x;
        Ok((f, (p2.w_axis.x / -f - p3.w_axis.x / -f).abs()))
    }

    /// A 3x4 row-major matrix as a 4x4 with the last row 0 0 0 1.
    pub fn mat3x4(&self, key: &str) -> Result<DMat4> {
        let v = self.get(key, 12)?;
        Ok(mat4_from_3x4(v))
    }

    pub fn mat3(&self, key: &str) -> Result<DMat3> {
        let v = self.get(key, 9)?;
        Ok(DMat3::from_cols(DVec3::new(v[0], v[3], v[6]), DVec3::new(v[1], v[4], v[7]), DVec3::new(v[2], v[5], v[8])))
    }
}

/// Row-major 3x4 [R | t] (12 values) as a 4x4 with the last row 0 0 0 1.
pub fn mat4_from_3x4(v: &[f64]) -> DMat4 {
    DMat4::from_cols(
        DVec4::new(v[0], v[4], v[8], 0.0),
        DVec4::new(v[1], v[5], v[9], 0.0),
        DVec4::new(v[2], v[6], v[10], 0.0),
        DVec4::new(v[3], v[7], v[11], 1.0),
    )
}

/// A rectified camera: its 3x4 projection (as 4x4) and image size.
#[derive(Clone, Copy, Debug)]
pub struct RectCamera {
    pub p_rect: DMat4,
    pub width: usize,
    pub height: usize,
}

impl RectCamera {
    pub fn focal(&self) -> f64 {
        self.p_rect.x_axis.x
    }
}

/// KITTI raw calibration of one drive date.
#[derive(Debug)]
pub struct KittiCalib {
    pub cam: RectCamera,
    /// Velodyne -> rectified camera frame of camera 0 (R_rect_00 * [R|T]).
    pub velo_to_rect: DMat4,
    /// Stereo baseline in metres between cameras 2 and 3.
    pub baseline: Option<f64>,
}

impl KittiCalib {
    /// Velodyne points to the camera's image: P_rect x R_rect_00 x [R|T], what `project` takes.
    pub fn velo_to_image(&self) -> DMat4 {
        self.cam.p_rect * self.velo_to_rect
    }

    /// Reads `calib_cam_to_cam.txt` and `calib_velo_to_cam.txt` from `dir` for camera `cam` (2 or 3).
    pub fn read(dir: &Path, cam: usize) -> Result<KittiCalib> {
        if !dir.is_dir() {
            bail!("--calib-dir {}: not a folder", dir.display());
        }
        let c2c = KeyValues::read(&dir.join("calib_cam_to_cam.txt"))?;
        let v2c = KeyValues::read(&dir.join("calib_velo_to_cam.txt"))?;
        let p_rect = c2c.mat3x4(&format!("P_rect_{cam:02}"))?;
        let size = c2c.get(&format!("S_rect_{cam:02}"), 2)?;
        let r_rect = DMat4::from_mat3(c2c.mat3("R_rect_00")?);
        let r = v2c.get("R", 9)?;
        let t = v2c.get("T", 3)?;
        let rt = mat4_from_3x4(&[r[0], r[1], r[2], t[0], r[3], r[4], r[5], t[1], r[6], r[7], r[8], t[2]]);
        let baseline = c2c.focal_baseline().ok().map(|(_, b)| b);
        Ok(KittiCalib {
            cam: RectCamera { p_rect, width: size[0].round() as usize, height: size[1].round() as usize },
            velo_to_rect: r_rect * rt,
            baseline,
        })
    }
}

/// odgpu's rig file: one rectified camera and several LiDARs, each with its extrinsic into the
/// camera frame. KITTI-style lines:
///
/// ```text
/// image_size: 518 518
/// P_rect: fx 0 cx 0  0 fy cy 0  0 0 1 0
/// T_cam_lidar_left: r11 r12 r13 tx  r21 r22 r23 ty  r31 r32 r33 tz
/// T_cam_lidar_top: ...
/// ```
///
/// Each `T_cam_<name>` maps points of LiDAR `<name>` (its own frame, KITTI Velodyne axes) into the
/// camera frame (x right, y down, z forward).
pub struct Rig {
    pub cam: RectCamera,
    pub lidars: Vec<(String, DMat4)>,
}

impl Rig {
    pub fn read(path: &Path) -> Result<Rig> {
        let kv = KeyValues::read(path)?;
        let size = kv.get("image_size", 2)?;
        let cam = RectCamera {
            p_rect: kv.mat3x4("P_rect")?,
            width: size[0].round() as usize,
            height: size[1].round() as usize,
        };
        let mut lidars = Vec::new();
        for key in kv.entries.keys() {
            if let Some(name) = key.strip_prefix("T_cam_") {
                lidars.push((name.to_string(), kv.mat3x4(key)?));
            }
        }
        if lidars.is_empty() {
            bail!("{}: no LiDAR extrinsics (lines T_cam_<name>: 12 values)", path.display());
        }
        if cam.width == 0 || cam.height == 0 {
            bail!("{}: image_size must be positive", path.display());
        }
        Ok(Rig { cam, lidars })
    }

    /// The rig file's text (what `odgpu synth` writes).
    pub fn to_text(&self) -> String {
        let mut s = format!("image_size: {} {}\n", self.cam.width, self.cam.height);
        s.push_str(&format!("P_rect: {}\n", fmt3x4(&self.cam.p_rect)));
        for (name, t) in &self.lidars {
            s.push_str(&format!("T_cam_{name}: {}\n", fmt3x4(t)));
        }
        s
    }
}

/// A 4x4 as its top three rows, row-major (KITTI's layout).
pub fn fmt3x4(m: &DMat4) -> String {
    let r = m.transpose();
    [r.x_axis, r.y_axis, r.z_axis]
        .iter()
        .flat_map(|row| [row.x, row.y, row.z, row.w])
        .map(|v| format!("{v:.12e}"))
        .collect::<Vec<_>>()
        .join(" ")
}
