//! `odgpu synth`: seeded procedural scenes rendered by a CPU ray caster into KITTI-layout
//! sequences: a rectified stereo pair, exact dense depth of the left camera, three simulated
//! 32-line LiDAR scans (each in its own frame) and the calibration, in two domains: street-like
//! sequences (the KITTI role, dense depth kept) and orchard rows (sparse depth only in training).

pub mod lidar;
pub mod scene;

use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use glam::{DMat3, DMat4, DVec3, DVec4};
use serde::{Deserialize, Serialize};

use crate::io::calib::{fmt3x4, RectCamera, Rig};
use crate::io::depth_files::{write_png, write_png16, DepthMap};
use crate::io::write_atomic;
use crate::lidar::velodyne::write_bin;
use crate::rng::Rng;
use lidar::{rig_lidars, scan, CalibrationError, LidarFaults};
use scene::{Group, Material, Prim, Scene, Shape};

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Domain {
    /// Road, buildings, poles: dense (stereo) plus sparse depth, the KITTI role.
    Street,
    /// Tree rows with trellis posts and wires: sparse LiDAR depth only, the orchard role.
    Orchard,
}

#[derive(Clone, Debug)]
pub struct SynthConfig {
    pub out: PathBuf,
    pub street_sequences: usize,
    pub orchard_sequences: usize,
    pub frames: usize,
    pub width: usize,
    pub height: usize,
    pub seed: u64,
    /// The faults the LiDAR scans carry (`LidarFaults::REAL` by default in `odgpu synth`).
    pub lidar_faults: LidarFaults,
}

/// What `synth.json` records about each sequence.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct SequenceInfo {
    pub name: String,
    pub domain: Domain,
    pub frames: usize,
    pub focal: f64,
    pub baseline: f64,
    pub lighting: String,
    /// Each LiDAR's calibration error in this sequence (absent in data from before the faults).
    #[serde(default)]
    pub lidar_calibration_error: Vec<CalibrationError>,
}

#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct SynthInfo {
    pub seed: u64,
    pub width: usize,
    pub height: usize,
    /// The faults of the LiDAR scans; None in data from before odgpu simulated them (1 cm of
    /// uniform range noise at the nominal calibration).
    #[serde(default)]
    pub lidar_faults: Option<LidarFaults>,
    pub sequences: Vec<SequenceInfo>,
}

struct Lighting {
    name: &'static str,
    sun: DVec3,
    sun_colour: DVec3,
    ambient: DVec3,
    sky_top: DVec3,
    sky_horizon: DVec3,
}

fn lighting(k: usize) -> Lighting {
    match k % 3 {
        0 => Lighting {
            name: "noon",
            sun: DVec3::new(0.3, 0.9, 0.3).normalize(),
            sun_colour: DVec3::new(1.0, 0.97, 0.9),
            ambient: DVec3::new(0.35, 0.38, 0.45),
            sky_top: DVec3::new(0.3, 0.5, 0.9),
            sky_horizon: DVec3::new(0.75, 0.85, 0.95),
        },
        1 => Lighting {
            name: "low sun",
            sun: DVec3::new(-0.8, 0.25, 0.5).normalize(),
            sun_colour: DVec3::new(1.0, 0.75, 0.5),
            ambient: DVec3::new(0.3, 0.27, 0.3),
            sky_top: DVec3::new(0.35, 0.45, 0.75),
            sky_horizon: DVec3::new(0.95, 0.75, 0.55),
        },
        _ => Lighting {
            name: "overcast",
            sun: DVec3::new(0.1, 1.0, 0.0).normalize(),
            sun_colour: DVec3::new(0.35, 0.35, 0.37),
            ambient: DVec3::new(0.6, 0.6, 0.62),
            sky_top: DVec3::new(0.7, 0.72, 0.75),
            sky_horizon: DVec3::new(0.85, 0.86, 0.88),
        },
    }
}

fn range(rng: &mut Rng, lo: f64, hi: f64) -> f64 {
    lo + (hi - lo) * rng.uniform()
}

fn group(prims: Vec<Prim>, centre: DVec3, radius: f64) -> Group {
    Group { centre, radius, prims }
}

/// Tree rows at x = +-row_half along z, with trellis posts and wires.
fn orchard(rng: &mut Rng, length: f64) -> Vec<Group> {
    let row_half = range(rng, 1.6, 2.2);
    let mut groups = Vec::new();
    for side in [-1.0, 1.0] {
        let x_row = side * row_half;
        let mut z = range(rng, -2.0, 0.0);
        while z < length {
            let x = x_row + range(rng, -0.15, 0.15);
            let trunk_h = range(rng, 0.7, 1.1);
            let r = range(rng, 0.06, 0.13);
            let mut prims = vec![Prim {
                shape: Shape::Cylinder { centre: DVec3::new(x, 0.0, z), radius: r, y1: trunk_h + 0.3 },
                material: Material::Bark,
            }];
            let canopy_r = range(rng, 0.55, 0.95);
            let top = DVec3::new(x, trunk_h + canopy_r * 0.8, z);
            for _ in 0..5 {
                let off = DVec3::new(range(rng, -0.5, 0.5), range(rng, -0.3, 0.5), range(rng, -0.5, 0.5)) * canopy_r;
                let rr = canopy_r * range(rng, 0.5, 0.8);
                prims.push(Prim { shape: Shape::Sphere { centre: top + off, radius: rr }, material: Material::Leaves });
            }
            let fruit = if rng.uniform() < 0.5 { DVec3::new(0.8, 0.1, 0.08) } else { DVec3::new(0.85, 0.7, 0.1) };
            for _ in 0..12 {
                let dir =
                    DVec3::new(range(rng, -1.0, 1.0), range(rng, -0.8, 0.6), range(rng, -1.0, 1.0)).normalize_or_zero();
                let c = top + dir * canopy_r * 1.02;
                prims
                    .push(Prim { shape: Shape::Sphere { centre: c, radius: 0.045 }, material: Material::Fruit(fruit) });
            }
            groups.push(group(prims, top, canopy_r * 2.2 + trunk_h));
            z += range(rng, 1.3, 2.4);
        }
        // Posts every ~8 m, wires between them at three heights.
        let mut zp = 0.0;
        while zp < length {
            let x = x_row + side * 0.25;
            groups.push(group(
                vec![Prim {
                    shape: Shape::Cylinder { centre: DVec3::new(x, 0.0, zp), radius: 0.05, y1: 2.3 },
                    material: Material::Wood,
                }],
                DVec3::new(x, 1.15, zp),
                1.3,
            ));
            let prims = [0.6, 1.2, 1.8]
                .iter()
                .map(|&y| Prim {
                    shape: Shape::Wire { x, y, z0: zp, z1: zp + 8.0, radius: 0.012 },
                    material: Material::Metal,
                })
                .collect();
            groups.push(group(prims, DVec3::new(x, 1.2, zp + 4.0), 4.3));
            zp += 8.0;
        }
    }
    groups
}

/// A road between buildings, with poles and parked boxes (cars).
fn street(rng: &mut Rng, length: f64) -> Vec<Group> {
    let mut groups = Vec::new();
    for side in [-1.0, 1.0] {
        let mut z = range(rng, -5.0, 0.0);
        while z < length + 10.0 {
            let depth = range(rng, 6.0, 14.0);
            let x0 = side * range(rng, 6.0, 9.0);
            let h = range(rng, 5.0, 15.0);
            let lo = DVec3::new(x0.min(x0 + side * 8.0), 0.0, z);
            let hi = DVec3::new(x0.max(x0 + side * 8.0), h, z + depth);
            let c = DVec3::new(range(rng, 0.4, 0.8), range(rng, 0.35, 0.7), range(rng, 0.3, 0.6));
            groups.push(group(
                vec![Prim { shape: Shape::Cuboid { lo, hi }, material: Material::Wall(c) }],
                (lo + hi) * 0.5,
                (hi - lo).length() * 0.5,
            ));
            z += depth + range(rng, 0.5, 4.0);
        }
        let mut zp = range(rng, 0.0, 6.0);
        while zp < length {
            let x = side * range(rng, 4.5, 5.5);
            groups.push(group(
                vec![Prim {
                    shape: Shape::Cylinder { centre: DVec3::new(x, 0.0, zp), radius: 0.1, y1: 4.5 },
                    material: Material::Metal,
                }],
                DVec3::new(x, 2.25, zp),
                2.3,
            ));
            if rng.uniform() < 0.6 {
                let cx = side * range(rng, 2.8, 3.6);
                let lo = DVec3::new(cx - 0.9, 0.2, zp + 1.0);
                let hi = DVec3::new(cx + 0.9, 1.5, zp + 5.2);
                let c = DVec3::new(rng.uniform(), rng.uniform(), rng.uniform()) * 0.8 + DVec3::splat(0.1);
                groups.push(group(
                    vec![Prim { shape: Shape::Cuboid { lo, hi }, material: Material::Wall(c) }],
                    (lo + hi) * 0.5,
                    2.5,
                ));
            }
            zp += range(rng, 9.0, 15.0);
        }
    }
    groups
}

/// Camera pose: origin and the rotation whose columns are the camera's x (right), y (down) and
/// z (forward) axes in the world.
pub(crate) struct Pose {
    origin: DVec3,
    rot: DMat3,
}

impl Pose {
    fn to_world(&self, p: DVec3) -> DVec3 {
        self.origin + self.rot * p
    }
}

fn pose(rng: &mut Rng, z: f64) -> Pose {
    let yaw = range(rng, -2.0, 2.0).to_radians();
    let pitch = range(rng, -1.5, 1.5).to_radians();
    let roll = range(rng, -1.0, 1.0).to_radians();
    // Camera axes before noise: x right = +x, y down = -y, z forward = +z.
    let base = DMat3::from_cols(DVec3::X, -DVec3::Y, DVec3::Z);
    let rot = DMat3::from_rotation_y(yaw) * DMat3::from_rotation_x(pitch) * DMat3::from_rotation_z(roll) * base;
    Pose { origin: DVec3::new(range(rng, -0.25, 0.25), range(rng, 1.25, 1.4), z), rot }
}

const MAX_RANGE: f64 = 80.0;

fn shade(scene: &Scene, light: &Lighting, o: DVec3, d: DVec3) -> (DVec3, Option<f64>) {
    match scene.trace(o, d, MAX_RANGE) {
        Some(h) => {
            let n = if h.normal.dot(d) > 0.0 { -h.normal } else { h.normal };
            let diffuse = n.dot(light.sun).max(0.0);
            (h.albedo * (light.ambient + light.sun_colour * diffuse), Some(h.t))
        }
        None => (scene.sky(d), None),
    }
}

/// Renders the view of a camera at `origin` with axes `rot`: pixel (x, y) looks through image
/// point (x + 1, y + 1) of P (the projection reference subtracts that 1 back). Returns sRGB8
/// and, per pixel, the camera-z depth (0 for sky).
fn render(
    scene: &Scene,
    light: &Lighting,
    cam: &Pose,
    f: f64,
    cx: f64,
    cy: f64,
    w: usize,
    h: usize,
) -> (Vec<u8>, Vec<f32>) {
    let mut rgb = vec![0u8; w * h * 3];
    let mut depth = vec![0f32; w * h];
    let threads = std::thread::available_parallelism().map_or(1, |n| n.get()).min(h.max(1));
    let rows_per = h.div_ceil(threads);
    std::thread::scope(|s| {
        for (chunk, (rgb_c, depth_c)) in
            rgb.chunks_mut(rows_per * w * 3).zip(depth.chunks_mut(rows_per * w)).enumerate()
        {
            s.spawn(move || {
                for (ry, (row_rgb, row_d)) in rgb_c.chunks_mut(w * 3).zip(depth_c.chunks_mut(w)).enumerate() {
                    let y = chunk * rows_per + ry;
                    for x in 0..w {
                        let dc = DVec3::new((x as f64 + 1.0 - cx) / f, (y as f64 + 1.0 - cy) / f, 1.0);
                        let d = (cam.rot * dc).normalize();
                        let (c, t) = shade(scene, light, cam.origin, d);
                        for k in 0..3 {
                            row_rgb[x * 3 + k] = (c[k].clamp(0.0, 1.0).powf(1.0 / 2.2) * 255.0).round() as u8;
                        }
                        // Camera-z depth: the hit distance along the optical axis.
                        row_d[x] = t.map_or(0.0, |t| (t / dc.length()) as f32);
                    }
                }
            });
        }
    });
    (rgb, depth)
}

fn kitti_cam_to_cam(cam: &RectCamera, baseline: f64) -> String {
    let f = cam.focal();
    let p3 = {
        let mut m = cam.p_rect;
        m.w_axis = DVec4::new(-f * baseline, 0.0, 0.0, 1.0);
        m
    };
    format!(
        "calib_time: synthetic (odgpu synth)\nS_rect_02: {w} {h}\nR_rect_00: 1 0 0 0 1 0 0 0 1\nP_rect_02: {}\nS_rect_03: {w} {h}\nP_rect_03: {}\n",
        fmt3x4(&cam.p_rect),
        fmt3x4(&p3),
        w = cam.width,
        h = cam.height
    )
}

/// A random stream for one part of the data, from the seed and the part's indices: the scenes
/// and poses, the calibration errors and each scan draw from their own, so that a fault's
/// setting changes nothing else.
fn stream(parts: &[u64]) -> Rng {
    let mut h = 0x5eed_u64;
    for p in parts {
        h = Rng::new(h ^ p.wrapping_mul(0x2545_f491_4f6c_dd1d)).next_u64();
    }
    Rng::new(h)
}

/// Which stream (`stream`'s second index) each part of a sequence draws from.
const CALIBRATION_STREAM: u64 = 1;
const SCAN_STREAM: u64 = 2;

/// Everything a sequence's frames are made from, rebuilt the same from the seed and its index.
struct SequenceWorld {
    domain: Domain,
    scene: Scene,
    light: Lighting,
    focal: f64,
    baseline: f64,
    cam: RectCamera,
    poses: Vec<Pose>,
}

fn sequence_world(seed: u64, k: usize, domain: Domain, frames: usize, w: usize, h: usize) -> SequenceWorld {
    let mut rng = Rng::new(seed.wrapping_mul(1_000_003).wrapping_add(k as u64));
    let step = range(&mut rng, 0.4, 0.8);
    let length = frames as f64 * step + MAX_RANGE;
    let light = lighting(k);
    let groups = match domain {
        Domain::Street => street(&mut rng, length),
        Domain::Orchard => orchard(&mut rng, length),
    };
    let scene = Scene {
        ground: if domain == Domain::Street { Material::Road } else { Material::Dirt },
        grass_half_width: if domain == Domain::Orchard { range(&mut rng, 0.4, 0.8) } else { 0.0 },
        groups,
        sky_top: light.sky_top,
        sky_horizon: light.sky_horizon,
    };
    // Focal lengths differ between sequences, so that the mean canonical camera matters.
    let focal = (w as f64 * range(&mut rng, 0.55, 0.95)).round();
    let baseline = range(&mut rng, 0.2, 0.3);
    let (cx, cy) = (w as f64 / 2.0, h as f64 / 2.0);
    let p_rect = DMat4::from_cols(
        DVec4::new(focal, 0.0, 0.0, 0.0),
        DVec4::new(0.0, focal, 0.0, 0.0),
        DVec4::new(cx, cy, 1.0, 0.0),
        DVec4::new(0.0, 0.0, 0.0, 1.0),
    );
    let cam = RectCamera { p_rect, width: w, height: h };
    let poses = (0..frames).map(|f| pose(&mut rng, f as f64 * step)).collect();
    SequenceWorld { domain, scene, light, focal, baseline, cam, poses }
}

impl SequenceWorld {
    /// The scans of one frame, one per unit of the rig, each from its true pose under `calib`.
    fn scans(
        &self,
        seed: u64,
        k: usize,
        frame: usize,
        calib: &[CalibrationError],
        faults: &LidarFaults,
    ) -> Vec<Vec<[f32; 4]>> {
        rig_lidars()
            .iter()
            .zip(calib)
            .enumerate()
            .map(|(u, (l, e))| {
                let mut rng = stream(&[seed, SCAN_STREAM, k as u64, frame as u64, u as u64]);
                scan(&self.scene, &self.poses[frame], &e.true_pose(&l.t_cam_lidar), faults, &mut rng)
            })
            .collect()
    }
}

/// Each unit's calibration error in sequence `k` at the settings of `faults`.
fn calibration_errors(seed: u64, k: usize, faults: &LidarFaults) -> Vec<CalibrationError> {
    CalibrationError::draw(&rig_lidars(), faults, &mut stream(&[seed, CALIBRATION_STREAM, k as u64]))
}

/// Generates every sequence under `cfg.out` and writes `synth.json` last.
pub fn generate(cfg: &SynthConfig, progress: &dyn Fn(usize, usize)) -> Result<SynthInfo> {
    if cfg.width < 32 || cfg.height < 32 || cfg.width > 4096 || cfg.height > 4096 {
        bail!("synth: image size {}x{} must be between 32 and 4096 on each side", cfg.width, cfg.height);
    }
    if cfg.frames == 0 || cfg.street_sequences + cfg.orchard_sequences == 0 {
        bail!("synth: need at least one frame and one sequence");
    }
    cfg.lidar_faults.check()?;
    if cfg.out.exists() && !cfg.out.is_dir() {
        bail!("{} exists and is not a folder", cfg.out.display());
    }
    std::fs::create_dir_all(&cfg.out).with_context(|| format!("cannot create {}", cfg.out.display()))?;
    let (w, h) = (cfg.width, cfg.height);
    let total = (cfg.street_sequences + cfg.orchard_sequences) * cfg.frames;
    let mut done = 0;
    let mut sequences = Vec::new();
    let domains = std::iter::repeat_n(Domain::Street, cfg.street_sequences)
        .chain(std::iter::repeat_n(Domain::Orchard, cfg.orchard_sequences));
    for (k, domain) in domains.enumerate() {
        let name = format!("{:02}_{}", k, if domain == Domain::Street { "street" } else { "orchard" });
        let dir = cfg.out.join(&name);
        let world = sequence_world(cfg.seed, k, domain, cfg.frames, w, h);
        let calib = calibration_errors(cfg.seed, k, &cfg.lidar_faults);
        let (focal, baseline, light) = (world.focal, world.baseline, &world.light);
        let (cx, cy) = (w as f64 / 2.0, h as f64 / 2.0);
        let lidars = rig_lidars();
        for sub in ["image_02/data", "image_03/data", "proj_depth/groundtruth/image_02"] {
            std::fs::create_dir_all(dir.join(sub))
                .with_context(|| format!("cannot create {}", dir.join(sub).display()))?;
        }
        for l in &lidars {
            std::fs::create_dir_all(dir.join("velodyne").join(l.name))?;
        }
        write_atomic(&dir.join("calib_cam_to_cam.txt"), kitti_cam_to_cam(&world.cam, baseline).as_bytes())?;
        // The nominal calibration: what the rig was measured to be, not where its units are.
        let rig = Rig { cam: world.cam, lidars: lidars.iter().map(|l| (l.name.to_string(), l.t_cam_lidar)).collect() };
        write_atomic(&dir.join("rig.txt"), rig.to_text().as_bytes())?;
        for (frame, pose) in world.poses.iter().enumerate() {
            let file = format!("{frame:010}");
            let (left, depth) = render(&world.scene, light, pose, focal, cx, cy, w, h);
            let right_pose = Pose { origin: pose.to_world(DVec3::new(baseline, 0.0, 0.0)), rot: pose.rot };
            let (right, _) = render(&world.scene, light, &right_pose, focal, cx, cy, w, h);
            write_png(&dir.join(format!("image_02/data/{file}.png")), w, h, image::ExtendedColorType::Rgb8, &left)?;
            write_png(&dir.join(format!("image_03/data/{file}.png")), w, h, image::ExtendedColorType::Rgb8, &right)?;
            write_png16(
                &dir.join(format!("proj_depth/groundtruth/image_02/{file}.png")),
                &DepthMap { width: w, height: h, data: depth },
            )?;
            for (l, pts) in lidars.iter().zip(world.scans(cfg.seed, k, frame, &calib, &cfg.lidar_faults)) {
                write_bin(&dir.join("velodyne").join(l.name).join(format!("{file}.bin")), &pts)?;
            }
            done += 1;
            progress(done, total);
        }
        sequences.push(SequenceInfo {
            name,
            domain: world.domain,
            frames: cfg.frames,
            focal,
            baseline,
            lighting: light.name.into(),
            lidar_calibration_error: calib,
        });
    }
    let info = SynthInfo { seed: cfg.seed, width: w, height: h, lidar_faults: Some(cfg.lidar_faults), sequences };
    write_atomic(&cfg.out.join("synth.json"), serde_json::to_string_pretty(&info)?.as_bytes())?;
    Ok(info)
}

/// The scans (one per unit of the rig, with its name) of `frame` of the `k`-th sequence of generated data,
/// taken again with other faults: the same scene, pose and calibration-error directions, so
/// `bench prep` can score each fault alone. With the data's own faults they are its files'.
pub fn rescan(info: &SynthInfo, k: usize, frame: usize, faults: &LidarFaults) -> Result<Vec<(String, Vec<[f32; 4]>)>> {
    let seq = info.sequences.get(k).with_context(|| format!("synth.json has no sequence {k}"))?;
    if info.lidar_faults.is_none() {
        bail!("{}: made by an odgpu from before the LiDAR faults; generate it again to rescan it", seq.name);
    }
    if frame >= seq.frames {
        bail!("{}: no frame {frame} (it has {})", seq.name, seq.frames);
    }
    faults.check()?;
    let world = sequence_world(info.seed, k, seq.domain, seq.frames, info.width, info.height);
    let scans = world.scans(info.seed, k, frame, &calibration_errors(info.seed, k, faults), faults);
    Ok(rig_lidars().iter().map(|l| l.name.to_string()).zip(scans).collect())
}

/// Reads the `synth.json` of a generated tree.
pub fn read_info(dir: &Path) -> Result<SynthInfo> {
    let p = dir.join("synth.json");
    let text = std::fs::read_to_string(&p).with_context(|| format!("cannot read {}", p.display()))?;
    serde_json::from_str(&text).with_context(|| format!("{}: not an odgpu synth description", p.display()))
}
