//! Procedural scenes for `odgpu synth`: primitives, their textures, and ray intersection.
//! World frame: x right, y up, z forward (along the row the camera drives down), metres.

use glam::DVec3;

/// What a ray hit: distance along the (unit) ray, normal, albedo.
#[derive(Clone, Copy, Debug)]
pub struct Hit {
    pub t: f64,
    pub normal: DVec3,
    pub albedo: DVec3,
}

#[derive(Clone, Copy, Debug)]
pub enum Material {
    Dirt,
    Grass,
    Bark,
    Leaves,
    Fruit(DVec3),
    Wood,
    Road,
    Wall(DVec3),
    Metal,
}

#[derive(Clone, Copy, Debug)]
pub enum Shape {
    /// The ground, y = 0.
    Ground,
    /// A vertical cylinder from y0 to y1.
    Cylinder {
        centre: DVec3,
        radius: f64,
        y1: f64,
    },
    Sphere {
        centre: DVec3,
        radius: f64,
    },
    /// An axis-aligned box.
    Cuboid {
        lo: DVec3,
        hi: DVec3,
    },
    /// A horizontal wire along z at (x, y) from z0 to z1 (a thin cylinder).
    Wire {
        x: f64,
        y: f64,
        z0: f64,
        z1: f64,
        radius: f64,
    },
}

#[derive(Clone, Copy, Debug)]
pub struct Prim {
    pub shape: Shape,
    pub material: Material,
}

/// A group of primitives with a bounding sphere (a tree, a post, a building), so that a ray
/// tests a few bounds instead of every primitive.
pub struct Group {
    pub centre: DVec3,
    pub radius: f64,
    pub prims: Vec<Prim>,
}

pub struct Scene {
    pub ground: Material,
    /// Half-width of the grass strip in the middle of the row (0: none) and the row's x centre.
    pub grass_half_width: f64,
    pub groups: Vec<Group>,
    pub sky_top: DVec3,
    pub sky_horizon: DVec3,
}

fn hash3(x: i64, y: i64, z: i64) -> f64 {
    let mut h = (x.wrapping_mul(73856093) ^ y.wrapping_mul(19349663) ^ z.wrapping_mul(83492791)) as u64;
    h ^= h >> 33;
    h = h.wrapping_mul(0xff51afd7ed558ccd);
    h ^= h >> 33;
    (h >> 11) as f64 / (1u64 << 53) as f64
}

/// Trilinear value noise in [0, 1).
pub fn noise(p: DVec3) -> f64 {
    let f = p.floor();
    let t = p - f;
    let s = t * t * (DVec3::splat(3.0) - 2.0 * t);
    let (x, y, z) = (f.x as i64, f.y as i64, f.z as i64);
    let mut acc = 0.0;
    for dz in 0..2 {
        for dy in 0..2 {
            for dx in 0..2 {
                let w = (if dx == 1 { s.x } else { 1.0 - s.x })
                    * (if dy == 1 { s.y } else { 1.0 - s.y })
                    * (if dz == 1 { s.z } else { 1.0 - s.z });
                acc += w * hash3(x + dx, y + dy, z + dz);
            }
        }
    }
    acc
}

fn fbm(p: DVec3) -> f64 {
    0.5 * noise(p) + 0.3 * noise(p * 2.7 + DVec3::splat(3.1)) + 0.2 * noise(p * 7.3 + DVec3::splat(9.7))
}

impl Material {
    /// Albedo at a world point: textures give stereo something to match.
    pub fn albedo(&self, p: DVec3) -> DVec3 {
        match *self {
            Material::Dirt => {
                let n = fbm(p * 3.0);
                DVec3::new(0.38, 0.29, 0.2) * (0.6 + 0.8 * n)
            }
            Material::Grass => {
                let n = fbm(p * 9.0);
                DVec3::new(0.22, 0.42, 0.14) * (0.5 + 0.9 * n)
            }
            Material::Bark => {
                let n = fbm(DVec3::new(p.x * 20.0, p.y * 3.0, p.z * 20.0));
                DVec3::new(0.3, 0.22, 0.15) * (0.5 + 0.8 * n)
            }
            Material::Leaves => {
                let n = noise(p * 25.0);
                let m = fbm(p * 4.0);
                DVec3::new(0.12 + 0.1 * m, 0.35 + 0.25 * n, 0.08) * (0.55 + 0.7 * n)
            }
            Material::Fruit(c) => c * (0.85 + 0.3 * noise(p * 40.0)),
            Material::Wood => DVec3::new(0.45, 0.4, 0.33) * (0.6 + 0.6 * fbm(p * DVec3::new(4.0, 30.0, 4.0))),
            Material::Road => {
                let n = fbm(p * 6.0);
                let stripe = (p.x.abs() < 0.08 && (p.z.rem_euclid(6.0)) < 3.0) as i32 as f64;
                DVec3::splat(0.25 + 0.15 * n).lerp(DVec3::splat(0.9), stripe)
            }
            Material::Wall(c) => {
                // Windows: a darker grid.
                let win = ((p.y.rem_euclid(3.0) > 1.0) && ((p.x + p.z).rem_euclid(2.5) > 1.2)) as i32 as f64;
                c * (0.7 + 0.5 * fbm(p * 2.0)) * (1.0 - 0.6 * win)
            }
            Material::Metal => DVec3::splat(0.55 + 0.2 * noise(p * 10.0)),
        }
    }
}

fn hit_sphere(o: DVec3, d: DVec3, c: DVec3, r: f64) -> Option<(f64, DVec3)> {
    let oc = o - c;
    let b = oc.dot(d);
    let cc = oc.length_squared() - r * r;
    let disc = b * b - cc;
    if disc < 0.0 {
        return None;
    }
    let s = disc.sqrt();
    let t = if -b - s > 1e-6 { -b - s } else { -b + s };
    (t > 1e-6).then(|| (t, (o + d * t - c) / r))
}

/// Whether a ray comes within `r` of `c` at a distance below `tmax`.
pub fn ray_near_sphere(o: DVec3, d: DVec3, c: DVec3, r: f64, tmax: f64) -> bool {
    let oc = c - o;
    let t = oc.dot(d);
    if t < -r || t - r > tmax {
        return false;
    }
    (oc - d * t.max(0.0)).length_squared() <= r * r || oc.length_squared() <= r * r
}

fn hit_cylinder(o: DVec3, d: DVec3, c: DVec3, r: f64, y1: f64) -> Option<(f64, DVec3)> {
    let (ox, oz) = (o.x - c.x, o.z - c.z);
    let a = d.x * d.x + d.z * d.z;
    if a < 1e-12 {
        return None;
    }
    let b = ox * d.x + oz * d.z;
    let cc = ox * ox + oz * oz - r * r;
    let disc = b * b - a * cc;
    if disc < 0.0 {
        return None;
    }
    let s = disc.sqrt();
    for t in [(-b - s) / a, (-b + s) / a] {
        if t > 1e-6 {
            let y = o.y + d.y * t;
            if y >= c.y && y <= y1 {
                let n = DVec3::new(ox + d.x * t, 0.0, oz + d.z * t) / r;
                return Some((t, n));
            }
        }
    }
    None
}

fn hit_box(o: DVec3, d: DVec3, lo: DVec3, hi: DVec3) -> Option<(f64, DVec3)> {
    let inv = DVec3::ONE / d;
    let t0 = (lo - o) * inv;
    let t1 = (hi - o) * inv;
    let tmin = t0.min(t1);
    let tmax = t0.max(t1);
    let (tn, tf) = (tmin.max_element(), tmax.min_element());
    if tf < tn.max(1e-6) {
        return None;
    }
    let t = if tn > 1e-6 { tn } else { tf };
    let p = o + d * t;
    let c = (lo + hi) * 0.5;
    let h = (hi - lo) * 0.5;
    let q = (p - c) / h;
    let n = if q.x.abs() >= q.y.abs() && q.x.abs() >= q.z.abs() {
        DVec3::new(q.x.signum(), 0.0, 0.0)
    } else if q.y.abs() >= q.z.abs() {
        DVec3::new(0.0, q.y.signum(), 0.0)
    } else {
        DVec3::new(0.0, 0.0, q.z.signum())
    };
    Some((t, n))
}

fn hit_wire(o: DVec3, d: DVec3, x: f64, y: f64, z0: f64, z1: f64, r: f64) -> Option<(f64, DVec3)> {
    // A cylinder along z: solve in the xy plane.
    let (ox, oy) = (o.x - x, o.y - y);
    let a = d.x * d.x + d.y * d.y;
    if a < 1e-12 {
        return None;
    }
    let b = ox * d.x + oy * d.y;
    let disc = b * b - a * (ox * ox + oy * oy - r * r);
    if disc < 0.0 {
        return None;
    }
    let t = (-b - disc.sqrt()) / a;
    let z = o.z + d.z * t;
    (t > 1e-6 && z >= z0 && z <= z1).then(|| (t, DVec3::new(ox + d.x * t, oy + d.y * t, 0.0) / r))
}

impl Prim {
    fn hit(&self, o: DVec3, d: DVec3) -> Option<(f64, DVec3)> {
        match self.shape {
            Shape::Ground => (d.y < -1e-9).then(|| (-o.y / d.y, DVec3::Y)),
            Shape::Cylinder { centre, radius, y1 } => hit_cylinder(o, d, centre, radius, y1),
            Shape::Sphere { centre, radius } => hit_sphere(o, d, centre, radius),
            Shape::Cuboid { lo, hi } => hit_box(o, d, lo, hi),
            Shape::Wire { x, y, z0, z1, radius } => hit_wire(o, d, x, y, z0, z1, radius),
        }
    }
}

impl Scene {
    /// The nearest hit along the unit ray (o, d) within `tmax`.
    pub fn trace(&self, o: DVec3, d: DVec3, tmax: f64) -> Option<Hit> {
        let mut best: Option<(f64, DVec3, Material)> = None;
        if let Some((t, n)) = (Prim { shape: Shape::Ground, material: self.ground }).hit(o, d) {
            if t < tmax {
                let p = o + d * t;
                let m = if p.x.abs() < self.grass_half_width { Material::Grass } else { self.ground };
                best = Some((t, n, m));
            }
        }
        for g in &self.groups {
            let limit = best.map_or(tmax, |b| b.0);
            if !ray_near_sphere(o, d, g.centre, g.radius, limit) {
                continue;
            }
            for p in &g.prims {
                if let Some((t, n)) = p.hit(o, d) {
                    if t < best.map_or(tmax, |b| b.0) {
                        best = Some((t, n, p.material));
                    }
                }
            }
        }
        best.map(|(t, n, m)| Hit { t, normal: n, albedo: m.albedo(o + d * t) })
    }

    /// Sky colour for a ray direction.
    pub fn sky(&self, d: DVec3) -> DVec3 {
        let k = d.y.clamp(0.0, 1.0).sqrt();
        self.sky_horizon.lerp(self.sky_top, k)
    }
}
