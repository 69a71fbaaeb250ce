//! Dense disparity from a rectified stereo pair: semi-global matching on the GPU
//! (shaders/stereo.wgsl): census cost, 4 or 8 path aggregation with P1 / adaptive P2, winner
//! takes all with a uniqueness test and parabola sub-pixel refinement, left-right consistency,
//! 3x3 median. Disparity 0 means invalid.

use anyhow::{bail, Result};
use bytemuck::{Pod, Zeroable};

use crate::gpu::{Gpu, KernelKey, Tensor};
use crate::io::depth_files::DepthMap;
use crate::io::image::RgbImage;

#[derive(Clone, Copy, Debug)]
pub struct SgmParams {
    /// Number of disparities searched (0 .. max_disp - 1), even.
    pub max_disp: usize,
    pub p1: u32,
    pub p2: u32,
    /// 4 (horizontal and vertical) or 8 (and diagonal) aggregation paths.
    pub paths: usize,
    /// Uniqueness ratio in percent (0 = off).
    pub uniqueness: u32,
    pub subpixel: bool,
    pub lr_check: bool,
    pub median: bool,
}

impl Default for SgmParams {
    fn default() -> SgmParams {
        SgmParams {
            max_disp: 64,
            p1: 10,
            p2: 120,
            paths: 8,
            uniqueness: 5,
            subpixel: true,
            lr_check: true,
            median: true,
        }
    }
}

#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable, Default)]
struct Params {
    width: u32,
    height: u32,
    ndisp: u32,
    p1: u32,
    p2: u32,
    dx: i32,
    dy: i32,
    starts: u32,
    uniqueness: u32,
    subpixel: u32,
    _pad: [u32; 2],
}

/// Luma (BT.601) on the 0..255 scale.
pub fn grey(img: &RgbImage) -> Vec<f32> {
    img.data.chunks_exact(3).map(|c| 255.0 * (0.299 * c[0] + 0.587 * c[1] + 0.114 * c[2])).collect()
}

fn key(entry: &'static str, ndisp: usize) -> KernelKey {
    KernelKey::new("stereo", entry).with_consts(format!("const MAXD: u32 = {ndisp}u;"))
}

fn groups(n: usize) -> [u32; 3] {
    [n.div_ceil(64) as u32, 1, 1]
}

/// Disparity of the left image (pixels, 0 = invalid) from grey images of equal size.
pub fn sgm(gpu: &Gpu, left: &[f32], right: &[f32], width: usize, height: usize, s: &SgmParams) -> Result<DepthMap> {
    if left.len() != width * height || right.len() != width * height {
        bail!("stereo: images of {} and {} pixels for {width}x{height}", left.len(), right.len());
    }
    if s.max_disp < 2 || !s.max_disp.is_multiple_of(2) || s.max_disp > 512 {
        bail!("stereo: --max-disp {} must be even, between 2 and 512", s.max_disp);
    }
    if s.max_disp >= width {
        bail!("stereo: --max-disp {} is not below the image width {width}", s.max_disp);
    }
    if s.paths != 4 && s.paths != 8 {
        bail!("stereo: --paths must be 4 or 8, got {}", s.paths);
    }
    if s.p1 == 0 || s.p2 < s.p1 || 8 * (48 + s.p2 as u64) >= 1 << 16 {
        bail!("stereo: need 0 < P1 <= P2 < 8144 (P1 {}, P2 {})", s.p1, s.p2);
    }
    if s.uniqueness >= 100 {
        bail!("stereo: --uniqueness {} must be a percentage below 100", s.uniqueness);
    }
    let n = width * height;
    let sums_bytes = (n * s.max_disp * 2) as u64;
    if sums_bytes > gpu.max_binding_bytes() {
        bail!(
            "stereo: {} disparities at {width}x{height} need a {} MiB cost sum, over this device's {} MiB storage \
             binding; use a smaller --max-disp or smaller images",
            s.max_disp,
            sums_bytes >> 20,
            gpu.max_binding_bytes() >> 20
        );
    }
    let base = Params {
        width: width as u32,
        height: height as u32,
        ndisp: s.max_disp as u32,
        p1: s.p1,
        p2: s.p2,
        uniqueness: s.uniqueness,
        subpixel: s.subpixel as u32,
        ..Default::default()
    };
    let (gl, gr) = (gpu.upload(&[n], left)?, gpu.upload(&[n], right)?);
    let census = |g: &Tensor| -> Result<Tensor> {
        let c = gpu.empty(&[2 * n])?;
        gpu.dispatch(&key("census_transform", s.max_disp), bytemuck::bytes_of(&base), &[g.ro(1), c.rw(2)], groups(n))?;
        Ok(c)
    };
    let (cl, cr) = (census(&gl)?, census(&gr)?);
    let sums = gpu.zeros(&[n * s.max_disp / 2])?;
    let dirs: &[(i32, i32)] = &[(1, 0), (-1, 0), (0, 1), (0, -1), (1, 1), (-1, 1), (1, -1), (-1, -1)];
    for &(dx, dy) in &dirs[..s.paths] {
        let starts = match (dx, dy) {
            (_, 0) => height,
            (0, _) => width,
            _ => width + height - 1,
        };
        let p = Params { dx, dy, starts: starts as u32, ..base };
        gpu.dispatch(
            &key("sgm_path", s.max_disp),
            bytemuck::bytes_of(&p),
            &[cl.ro(3), cr.ro(4), sums.rw(5), gl.ro(6)],
            groups(starts),
        )?;
    }
    let (dl, dr) = (gpu.empty(&[n])?, gpu.empty(&[n])?);
    gpu.dispatch(
        &key("sgm_select", s.max_disp),
        bytemuck::bytes_of(&base),
        &[sums.ro(7), dl.rw(8), dr.rw(9)],
        groups(n),
    )?;
    drop(sums);
    let mut disp = dl;
    if s.lr_check {
        let out = gpu.empty(&[n])?;
        gpu.dispatch(
            &key("lr_check", s.max_disp),
            bytemuck::bytes_of(&base),
            &[disp.ro(10), dr.ro(11), out.rw(12)],
            groups(n),
        )?;
        disp = out;
    }
    if s.median {
        let out = gpu.empty(&[n])?;
        gpu.dispatch(&key("median3x3", s.max_disp), bytemuck::bytes_of(&base), &[disp.ro(10), out.rw(12)], groups(n))?;
        disp = out;
    }
    Ok(DepthMap { width, height, data: gpu.to_vec(&disp)? })
}

/// Depth in metres from disparity: f * B / (d + doffs), 0 where the disparity is invalid.
pub fn disparity_to_depth(d: &DepthMap, focal: f64, baseline: f64, doffs: f64) -> DepthMap {
    let data = d
        .data
        .iter()
        .map(
            |&v| if v > 0.0 && (v as f64 + doffs) > 0.0 { (focal * baseline / (v as f64 + doffs)) as f32 } else { 0.0 },
        )
        .collect();
    DepthMap { width: d.width, height: d.height, data }
}

/// Stereo accuracy against ground truth disparity (non-finite or <= 0 = no truth).
#[derive(Clone, Copy, Debug)]
pub struct StereoScore {
    /// Percent of truth pixels with |err| > 1 and > 2 px, an invalid estimate counting as an error.
    pub bad1: f64,
    pub bad2: f64,
    /// Mean |err| over truth pixels that have an estimate.
    pub epe: f64,
    /// Percent of truth pixels with an estimate.
    pub density: f64,
}

pub fn score(est: &DepthMap, truth: &[f32]) -> StereoScore {
    let (mut n, mut valid, mut b1, mut b2, mut sum) = (0usize, 0usize, 0usize, 0usize, 0f64);
    for (e, t) in est.data.iter().zip(truth) {
        if !(t.is_finite() && *t > 0.0) {
            continue;
        }
        n += 1;
        if *e > 0.0 {
            valid += 1;
            let err = (*e - *t).abs() as f64;
            sum += err;
            b1 += (err > 1.0) as usize;
            b2 += (err > 2.0) as usize;
        } else {
            b1 += 1;
            b2 += 1;
        }
    }
    let pct = |k: usize| 100.0 * k as f64 / n.max(1) as f64;
    StereoScore { bad1: pct(b1), bad2: pct(b2), epe: sum / valid.max(1) as f64, density: pct(valid) }
}
