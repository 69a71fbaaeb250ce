//! `odgpu synth`: seeded procedural scenes rendered by a CPU ray caster into KITTI-layout
//! sequences: a rectified stereo pair, exact dense depth of the left camera, three simulated
//! 32-line LiDAR scans (each in its own frame) and the calibration, in two domains: street-like
//! sequences (the KITTI role, dense depth kept) and orchard rows (sparse depth only in training).

pub mod scene;

use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use glam::{DMat3, DMat4, DVec3, DVec4};
use serde::{Deserialize, Serialize};

use crate::data::calib::{fmt3x4, RectCamera, Rig};
use crate::io::depth_files::{write_png, write_png16, DepthMap};
use crate::io::write_atomic;
use crate::lidar::velodyne::write_bin;
use crate::rng::Rng;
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
}

#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct SynthInfo {
    pub seed: u64,
    pub width: usize,
    pub height: usize,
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
struct Pose {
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

/// A LiDAR mounted on the camera rig: name and its pose in the camera frame.
struct Lidar {
    name: &'static str,
    /// LiDAR frame -> camera frame (x forward, y left, z up -> x right, y down, z forward).
    t_cam_lidar: DMat4,
}

/// The paper's rig: three 32-line units, two side-mounted (yawed outward) and one on top.
fn rig_lidars() -> Vec<Lidar> {
    let unit = |name, t: DVec3, yaw_deg: f64| {
        // Axes of the LiDAR in camera coordinates before yaw: forward = +z, left = -x, up = -y.
        let base = DMat3::from_cols(DVec3::Z, -DVec3::X, -DVec3::Y);
        let rot = DMat3::from_rotation_y(-yaw_deg.to_radians()) * base;
        Lidar {
            name,
            t_cam_lidar: DMat4::from_cols(
                rot.x_axis.extend(0.0),
                rot.y_axis.extend(0.0),
                rot.z_axis.extend(0.0),
                t.extend(1.0),
            ),
        }
    };
    vec![
        unit("lidar_left", DVec3::new(-0.75, 0.15, -0.1), 25.0),
        unit("lidar_top", DVec3::new(0.0, -0.45, -0.3), 0.0),
        unit("lidar_right", DVec3::new(0.75, 0.15, -0.1), -25.0),
    ]
}

/// One 32-line, 360-degree scan in the LiDAR's own frame: elevation -25 .. +15 degrees,
/// 0.4-degree azimuth steps, returns within 80 m, 1 cm range noise.
fn scan(scene: &Scene, cam: &Pose, lidar: &Lidar, rng: &mut Rng) -> Vec<[f32; 4]> {
    let to_cam = lidar.t_cam_lidar;
    let origin_cam = to_cam.w_axis.truncate();
    let origin = cam.to_world(origin_cam);
    let mut pts = Vec::new();
    for line in 0..32 {
        let el = (-25.0 + 40.0 * line as f64 / 31.0).to_radians();
        for step in 0..900 {
            let az = (step as f64 * 0.4).to_radians();
            let dl = DVec3::new(el.cos() * az.cos(), el.cos() * az.sin(), el.sin());
            let dw = (cam.rot * to_cam.transform_vector3(dl)).normalize();
            if let Some(h) = scene.trace(origin, dw, MAX_RANGE) {
                let r = h.t + (rng.uniform() - 0.5) * 0.02;
                let p = dl * r;
                let reflect = (h.albedo.element_sum() / 3.0) as f32;
                pts.push([p.x as f32, p.y as f32, p.z as f32, reflect]);
            }
        }
    }
    pts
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

/// Generates every sequence under `cfg.out` and writes `synth.json` last.
pub fn generate(cfg: &SynthConfig, progress: &dyn Fn(usize, usize)) -> Result<SynthInfo> {
    if cfg.width < 32 || cfg.height < 32 || cfg.width > 4096 || cfg.height > 4096 {
        bail!("synth: image size {}x{} must be between 32 and 4096 on each side", cfg.width, cfg.height);
    }
    if cfg.frames == 0 || cfg.street_sequences + cfg.orchard_sequences == 0 {
        bail!("synth: need at least one frame and one sequence");
    }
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
        let mut rng = Rng::new(cfg.seed.wrapping_mul(1_000_003).wrapping_add(k as u64));
        let name = format!("{:02}_{}", k, if domain == Domain::Street { "street" } else { "orchard" });
        let dir = cfg.out.join(&name);
        let step = range(&mut rng, 0.4, 0.8);
        let length = cfg.frames as f64 * step + MAX_RANGE;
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
        let lidars = rig_lidars();
        for sub in ["image_02/data", "image_03/data", "proj_depth/groundtruth/image_02"] {
            std::fs::create_dir_all(dir.join(sub))
                .with_context(|| format!("cannot create {}", dir.join(sub).display()))?;
        }
        for l in &lidars {
            std::fs::create_dir_all(dir.join("velodyne").join(l.name))?;
        }
        write_atomic(&dir.join("calib_cam_to_cam.txt"), kitti_cam_to_cam(&cam, baseline).as_bytes())?;
        let rig = Rig { cam, lidars: lidars.iter().map(|l| (l.name.to_string(), l.t_cam_lidar)).collect() };
        write_atomic(&dir.join("rig.txt"), rig.to_text().as_bytes())?;
        for frame in 0..cfg.frames {
            let pose = pose(&mut rng, frame as f64 * step);
            let file = format!("{frame:010}");
            let (left, depth) = render(&scene, &light, &pose, focal, cx, cy, w, h);
            let right_pose = Pose { origin: pose.to_world(DVec3::new(baseline, 0.0, 0.0)), rot: pose.rot };
            let (right, _) = render(&scene, &light, &right_pose, focal, cx, cy, w, h);
            write_png(&dir.join(format!("image_02/data/{file}.png")), w, h, image::ExtendedColorType::Rgb8, &left)?;
            write_png(&dir.join(format!("image_03/data/{file}.png")), w, h, image::ExtendedColorType::Rgb8, &right)?;
            write_png16(
                &dir.join(format!("proj_depth/groundtruth/image_02/{file}.png")),
                &DepthMap { width: w, height: h, data: depth },
            )?;
            for l in &lidars {
                write_bin(
                    &dir.join("velodyne").join(l.name).join(format!("{file}.bin")),
                    &scan(&scene, &pose, l, &mut rng),
                )?;
            }
            done += 1;
            progress(done, total);
        }
        sequences.push(SequenceInfo { name, domain, frames: cfg.frames, focal, baseline, lighting: light.name.into() });
    }
    let info = SynthInfo { seed: cfg.seed, width: w, height: h, sequences };
    write_atomic(&cfg.out.join("synth.json"), serde_json::to_string_pretty(&info)?.as_bytes())?;
    Ok(info)
}

/// Reads the `synth.json` of a generated tree.
pub fn read_info(dir: &Path) -> Result<SynthInfo> {
    let p = dir.join("synth.json");
    let text = std::fs::read_to_string(&p).with_context(|| format!("cannot read {}", p.display()))?;
    serde_json::from_str(&text).with_context(|| format!("{}: not an odgpu synth description", p.display()))
}
