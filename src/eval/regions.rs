//! Where in a frame an evaluation looks: the exact depth's discontinuities (depth edges), and the
//! gaps between projected LiDAR points. The paper says the stereo supervision should help where
//! LiDAR has no point; these masks let that be measured there.

/// The depth edges every odgpu report uses: a step of over 10 % between neighbouring pixels,
/// widened by 2 pixels to each side (where a calibration error of a few tenths of a degree, or
/// a model's blur, moves a label or a prediction across the step).
pub const EDGE_STEP: f32 = 0.1;
pub const EDGE_RADIUS: usize = 2;

/// Pixels within `radius` (Chebyshev distance) of a depth edge of `depth` (row-major, `w` x `h`,
/// 0 = no depth): an edge lies between 4-neighbours whose depths differ by more than `rel` of
/// the nearer one, or where one of them has no depth (the sky) and the other has.
pub fn depth_edges(depth: &[f32], w: usize, h: usize, rel: f32, radius: usize) -> Vec<bool> {
    assert_eq!(depth.len(), w * h, "depth_edges: {} values for {w}x{h}", depth.len());
    let step = |a: f32, b: f32| {
        let (a, b) = (a.max(0.0), b.max(0.0));
        if (a > 0.0) != (b > 0.0) {
            return true;
        }
        a > 0.0 && (a - b).abs() > rel * a.min(b)
    };
    let mut seed = vec![false; w * h];
    for y in 0..h {
        for x in 0..w {
            let i = y * w + x;
            if x + 1 < w && step(depth[i], depth[i + 1]) {
                seed[i] = true;
                seed[i + 1] = true;
            }
            if y + 1 < h && step(depth[i], depth[i + w]) {
                seed[i] = true;
                seed[i + w] = true;
            }
        }
    }
    dilate(&seed, w, h, radius)
}

/// Pixels farther than `distance` pixels (Chebyshev) from every pixel where `points` is set (> 0):
/// the gaps between projected LiDAR points.
pub fn gaps(points: &[f32], w: usize, h: usize, distance: usize) -> Vec<bool> {
    assert_eq!(points.len(), w * h, "gaps: {} values for {w}x{h}", points.len());
    let set: Vec<bool> = points.iter().map(|&p| p > 0.0).collect();
    dilate(&set, w, h, distance).into_iter().map(|near| !near).collect()
}

/// `mask` grown by `r` pixels in every direction (a square structuring element), separably.
fn dilate(mask: &[bool], w: usize, h: usize, r: usize) -> Vec<bool> {
    if r == 0 {
        return mask.to_vec();
    }
    // Along rows, then along columns, each with a running count of set pixels in the window.
    let mut rows = vec![false; w * h];
    for y in 0..h {
        let line = &mask[y * w..(y + 1) * w];
        let mut count = line[..r.min(w)].iter().filter(|m| **m).count();
        for x in 0..w {
            if x + r < w && line[x + r] {
                count += 1;
            }
            if x > r && line[x - r - 1] {
                count -= 1;
            }
            rows[y * w + x] = count > 0;
        }
    }
    let mut out = vec![false; w * h];
    for x in 0..w {
        let at = |y: usize| rows[y * w + x];
        let mut count = (0..r.min(h)).filter(|&y| at(y)).count();
        for y in 0..h {
            if y + r < h && at(y + r) {
                count += 1;
            }
            if y > r && at(y - r - 1) {
                count -= 1;
            }
            out[y * w + x] = count > 0;
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The plain definition: set where any pixel within the square of side 2r+1 is set.
    fn dilate_reference(mask: &[bool], w: usize, h: usize, r: usize) -> Vec<bool> {
        (0..w * h)
            .map(|i| {
                let (x, y) = ((i % w) as isize, (i / w) as isize);
                let r = r as isize;
                (-r..=r).any(|dy| {
                    (-r..=r).any(|dx| {
                        let (u, v) = (x + dx, y + dy);
                        u >= 0 && v >= 0 && u < w as isize && v < h as isize && mask[v as usize * w + u as usize]
                    })
                })
            })
            .collect()
    }

    #[test]
    fn dilate_matches_the_plain_definition_on_awkward_shapes() {
        let mut rng = crate::rng::Rng::new(5);
        for (w, h, r) in [(1, 1, 0), (1, 7, 2), (9, 1, 3), (13, 11, 1), (17, 5, 4), (6, 6, 9)] {
            let mask: Vec<bool> = (0..w * h).map(|_| rng.uniform() < 0.08).collect();
            assert_eq!(dilate(&mask, w, h, r), dilate_reference(&mask, w, h, r), "{w}x{h} r {r}");
        }
    }

    #[test]
    fn an_edge_is_a_depth_step_or_the_sky_and_gaps_are_far_from_points() {
        // A wall at 5 m on the left half, 10 m on the right, and a sky column at the far right.
        let (w, h) = (10, 4);
        let depth: Vec<f32> =
            (0..w * h).map(|i| [5.0, 10.0, 0.0][((i % w) >= 5) as usize + ((i % w) == 9) as usize]).collect();
        let e = depth_edges(&depth, w, h, 0.1, 0);
        for y in 0..h {
            let row: Vec<usize> = (0..w).filter(|&x| e[y * w + x]).collect();
            assert_eq!(row, vec![4, 5, 8, 9], "row {y}");
        }
        // A 3% change is not an edge at rel 0.1; radius 1 widens each edge by a pixel.
        let smooth: Vec<f32> = (0..w * h).map(|i| 5.0 * (1.0 + 0.03 * (i % w) as f32)).collect();
        assert!(depth_edges(&smooth, w, h, 0.1, 1).iter().all(|e| !e));
        assert_eq!(depth_edges(&depth, w, h, 0.1, 1).iter().filter(|e| **e).count(), h * 7);
        let mut points = vec![0.0; w * h];
        points[0] = 3.0;
        let g = gaps(&points, w, h, 2);
        assert_eq!(g.iter().filter(|g| !**g).count(), 9, "the 3x3 corner within 2 px of the point");
    }
}
