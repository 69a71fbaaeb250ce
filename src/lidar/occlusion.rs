//! Removing LiDAR points the camera cannot see. A LiDAR mounted beside the camera (the paper's
//! orchard rig has side-mounted units) sees surfaces behind a trunk that the camera does not;
//! projected, those far points land inside the trunk's image, interleaved with the trunk's own
//! near points, and would teach the model the wrong depth there.
//!
//! The test, per projected point p at depth z: look at the other points within `radius` pixels;
//! call one *nearer* when its depth is below z * (1 - margin). If nearer points surround p, in at
//! least three of the four quadrants around it, p sits inside a nearer surface's footprint and is
//! removed. A background point at the silhouette's edge has nearer points on one side only and is
//! kept, so the filter removes occluded points without eating the background next to every edge.

use crate::io::depth_files::DepthMap;

#[derive(Clone, Copy, Debug)]
pub struct OcclusionFilter {
    /// Neighbourhood half-width in pixels (about the gap between LiDAR rows in the image).
    pub radius: usize,
    /// Relative depth step that counts as nearer (0.1: 10 % closer).
    pub margin: f64,
}

impl Default for OcclusionFilter {
    fn default() -> OcclusionFilter {
        OcclusionFilter { radius: 4, margin: 0.1 }
    }
}

impl OcclusionFilter {
    /// Zeroes the points judged occluded; returns how many.
    pub fn apply(&self, d: &mut DepthMap) -> usize {
        let (w, h) = (d.width, d.height);
        let r = self.radius as isize;
        let src = d.data.clone();
        let mut removed = 0;
        for y in 0..h {
            for x in 0..w {
                let z = src[y * w + x];
                if z <= 0.0 {
                    continue;
                }
                let limit = z as f64 * (1.0 - self.margin);
                let mut quadrants = [false; 4];
                for dy in -r..=r {
                    let yy = y as isize + dy;
                    if yy < 0 || yy >= h as isize {
                        continue;
                    }
                    for dx in -r..=r {
                        let xx = x as isize + dx;
                        if (dx == 0 && dy == 0) || xx < 0 || xx >= w as isize {
                            continue;
                        }
                        let q = src[yy as usize * w + xx as usize];
                        if q > 0.0 && (q as f64) < limit {
                            // Four quadrants turning around p, each including one half-axis.
                            let k = match (dx, dy) {
                                (dx, dy) if dx <= 0 && dy < 0 => 0,
                                (dx, dy) if dx > 0 && dy <= 0 => 1,
                                (dx, dy) if dx >= 0 && dy > 0 => 2,
                                _ => 3,
                            };
                            quadrants[k] = true;
                        }
                    }
                }
                if quadrants.iter().filter(|q| **q).count() >= 3 {
                    d.data[y * w + x] = 0.0;
                    removed += 1;
                }
            }
        }
        removed
    }
}
