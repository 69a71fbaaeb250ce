//! `odgpu bench prep`: data preparation against the exact depth of `odgpu synth` data. Stereo
//! (SGM) and LiDAR projection (three units through the rig, with and without the occlusion
//! filter) on every frame, scored against the rendered ground truth.

use std::path::Path;

use anyhow::{Context, Result};

use crate::eval::regions::{depth_edges, EDGE_RADIUS, EDGE_STEP};
use crate::gpu::Gpu;
use crate::io::calib::Rig;
use crate::io::depth_files::read_png16;
use crate::io::depth_files::DepthMap;
use crate::io::image::load_rgb;
use crate::lidar::occlusion::OcclusionFilter;
use crate::lidar::project::{project_rig_frame, project_rig_scans, ProjectOptions};
use crate::stereo::{disparity_to_depth, grey, score, sgm, SgmParams};
use crate::synth::lidar::LidarFaults;
use crate::synth::{read_info, rescan};

#[derive(Clone, Copy, Debug, Default)]
pub struct PrepScore {
    pub frames: usize,
    /// Stereo: disparity bad-2 (% of truth pixels, missing counted), density (%), depth AbsRel.
    pub stereo_bad2: f64,
    pub stereo_density: f64,
    pub stereo_abs_rel: f64,
    /// Stereo depth AbsRel over the truth depths of each `RANGES` bin (NaN for an empty one).
    pub stereo_abs_rel_by_range: [f64; 4],
    /// LiDAR: projected pixels per frame, % of them off the truth by more than 5 %, before and
    /// after the occlusion filter, and how many the filter removed that were right.
    pub lidar_pixels: f64,
    pub lidar_wrong: f64,
    pub lidar_wrong_filtered: f64,
    pub filter_removed: f64,
    pub filter_removed_right: f64,
    pub lidar_abs_rel: f64,
    /// The LiDAR labels against the exact depth, overall and at its depth edges, before and
    /// after the occlusion filter.
    pub lidar: LabelError,
    pub lidar_filtered: LabelError,
}

/// Projected LiDAR labels against the exact depth, per frame: overall and at the exact depth's
/// edges (`eval::regions::depth_edges`).
#[derive(Clone, Copy, Debug, Default)]
pub struct LabelError {
    /// Labelled pixels per frame, and those of them at depth edges.
    pub pixels: f64,
    pub edge_pixels: f64,
    /// AbsRel over the labelled pixels, and the % of them off by more than 5 %.
    pub abs_rel: f64,
    pub wrong: f64,
    /// The same at depth edges.
    pub edge_abs_rel: f64,
    pub edge_wrong: f64,
}

/// Sums behind a `LabelError`: (AbsRel sum, labels, labels off by > 5 %), overall and at edges.
#[derive(Default)]
struct LabelSums {
    frames: usize,
    all: (f64, usize, usize),
    edges: (f64, usize, usize),
}

impl LabelSums {
    fn add(&mut self, labels: &DepthMap, truth: &DepthMap, edges: &[bool]) {
        self.frames += 1;
        for ((&e, &g), &at_edge) in labels.data.iter().zip(&truth.data).zip(edges) {
            if e > 0.0 && g > 0.0 {
                let r = ((e - g).abs() / g) as f64;
                for s in [Some(&mut self.all), at_edge.then_some(&mut self.edges)].into_iter().flatten() {
                    s.0 += r;
                    s.1 += 1;
                    s.2 += (r > 0.05) as usize;
                }
            }
        }
    }

    fn finish(&self) -> LabelError {
        let frames = self.frames.max(1) as f64;
        let ratio = |a: f64, n: usize| if n > 0 { a / n as f64 } else { f64::NAN };
        LabelError {
            pixels: self.all.1 as f64 / frames,
            edge_pixels: self.edges.1 as f64 / frames,
            abs_rel: ratio(self.all.0, self.all.1),
            wrong: 100.0 * ratio(self.all.2 as f64, self.all.1),
            edge_abs_rel: ratio(self.edges.0, self.edges.1),
            edge_wrong: 100.0 * ratio(self.edges.2 as f64, self.edges.1),
        }
    }
}

/// One fault of synth's LiDARs alone, re-scanned over the same frames, and its labels' error.
#[derive(Clone, Debug)]
pub struct FaultScore {
    pub name: &'static str,
    pub faults: LidarFaults,
    pub raw: LabelError,
    pub filtered: LabelError,
}

/// Each LiDAR fault of the data in `dir` alone, then none and all of them: every frame (or the
/// first `max_frames` of each sequence) scanned again with those faults from the same poses,
/// projected through the rig's nominal calibration and scored against the exact depth, before
/// and after the occlusion filter.
pub fn bench_faults(dir: &Path, max_frames: usize) -> Result<Vec<FaultScore>> {
    let info = read_info(dir)?;
    let data = info.lidar_faults.with_context(|| {
        format!("{}: made by an odgpu from before the LiDAR faults; generate it again", dir.display())
    })?;
    if data == LidarFaults::NONE {
        anyhow::bail!("{}: made with --lidar-faults none, so there is no fault to take apart", dir.display());
    }
    let variants: [(&str, LidarFaults); 5] = [
        ("none", LidarFaults::NONE),
        ("calibration error", data.calibration_only()),
        ("range noise", data.noise_only()),
        ("dropout", data.dropout_only()),
        ("all (as in the data)", data),
    ];
    let filter = OcclusionFilter::default();
    let mut sums: Vec<(LabelSums, LabelSums)> = variants.iter().map(|_| Default::default()).collect();
    for (k, seq) in info.sequences.iter().enumerate() {
        let sd = dir.join(&seq.name);
        let rig = Rig::read(&sd.join("rig.txt"))?;
        for frame in 0..seq.frames.min(max_frames) {
            let f = format!("{frame:010}");
            let truth = read_png16(&sd.join(format!("proj_depth/groundtruth/image_02/{f}.png")))?;
            let edges = depth_edges(&truth.data, truth.width, truth.height, EDGE_STEP, EDGE_RADIUS);
            for ((_, faults), (raw, filtered)) in variants.iter().zip(&mut sums) {
                let mut named = rescan(&info, k, frame, faults)?;
                // In the rig file's order.
                let scans = rig
                    .lidars
                    .iter()
                    .map(|(name, _)| {
                        let i = named.iter().position(|(n, _)| n == name).with_context(|| {
                            format!("{}: LiDAR {name} is not one that synth scans", sd.join("rig.txt").display())
                        })?;
                        Ok(named.swap_remove(i).1)
                    })
                    .collect::<Result<Vec<_>>>()?;
                let (mut labels, _) = project_rig_scans(&rig, &scans, &ProjectOptions::default());
                raw.add(&labels, &truth, &edges);
                filter.apply(&mut labels);
                filtered.add(&labels, &truth, &edges);
            }
        }
    }
    Ok(variants
        .iter()
        .zip(&sums)
        .map(|(&(name, faults), (raw, filtered))| FaultScore {
            name,
            faults,
            raw: raw.finish(),
            filtered: filtered.finish(),
        })
        .collect())
}

/// The truth-depth bins (m) of `PrepScore::stereo_abs_rel_by_range`.
pub const RANGES: [(f32, f32); 4] = [(0.0, 10.0), (10.0, 20.0), (20.0, 40.0), (40.0, 80.0)];

fn abs_rel(est: &[f32], truth: &[f32]) -> (f64, usize) {
    let (mut s, mut n) = (0.0, 0);
    for (e, t) in est.iter().zip(truth) {
        if *e > 0.0 && *t > 0.0 {
            s += ((e - t).abs() / t) as f64;
            n += 1;
        }
    }
    (s, n)
}

/// Scores every frame of every sequence in `dir` (or the first `max_frames` of each).
pub fn bench_prep(gpu: &Gpu, dir: &Path, max_disp: usize, max_frames: usize) -> Result<PrepScore> {
    let info = read_info(dir)?;
    let mut t = PrepScore::default();
    let (mut st_ar, mut st_n, mut li_ar, mut li_n) = (0.0, 0usize, 0.0, 0usize);
    let mut by_range = [(0.0, 0usize); 4];
    let filter = OcclusionFilter::default();
    let (mut raw, mut filtered) = (LabelSums::default(), LabelSums::default());
    for seq in &info.sequences {
        let sd = dir.join(&seq.name);
        let rig = Rig::read(&sd.join("rig.txt"))?;
        for frame in 0..seq.frames.min(max_frames) {
            let f = format!("{frame:010}");
            let truth = read_png16(&sd.join(format!("proj_depth/groundtruth/image_02/{f}.png")))?;
            let l = load_rgb(&sd.join(format!("image_02/data/{f}.png")))?;
            let r = load_rgb(&sd.join(format!("image_03/data/{f}.png")))?;
            let disp = sgm(gpu, &grey(&l), &grey(&r), l.width, l.height, &SgmParams { max_disp, ..Default::default() })
                .with_context(|| format!("{}: stereo on frame {f}", seq.name))?;
            let fb = seq.focal * seq.baseline;
            let true_disp: Vec<f32> = truth
                .data
                .iter()
                .map(|&z| if z > 0.0 && (fb / z as f64) < max_disp as f64 { (fb / z as f64) as f32 } else { f32::NAN })
                .collect();
            let s = score(&disp, &true_disp);
            t.stereo_bad2 += s.bad2;
            t.stereo_density += s.density;
            // Depth clipped to the scenes' 80 m range, as depth evaluations clip predictions.
            let mut depth = disparity_to_depth(&disp, seq.focal, seq.baseline, 0.0).data;
            depth.iter_mut().for_each(|v| *v = v.min(80.0));
            let masked: Vec<f32> =
                truth.data.iter().zip(&true_disp).map(|(z, d)| if d.is_finite() { *z } else { 0.0 }).collect();
            let (a, n) = abs_rel(&depth, &masked);
            st_ar += a;
            st_n += n;
            for (bin, &(lo, hi)) in by_range.iter_mut().zip(&RANGES) {
                let inside: Vec<f32> = masked.iter().map(|&z| if z >= lo && z < hi { z } else { 0.0 }).collect();
                let (a, n) = abs_rel(&depth, &inside);
                bin.0 += a;
                bin.1 += n;
            }
            // LiDAR: the three scans through the rig.
            let (mut sparse, _) = project_rig_frame(&rig, &sd.join("velodyne"), &f, &ProjectOptions::default())?;
            let wrong = |d: &[f32]| {
                let (mut px, mut bad) = (0usize, 0usize);
                for (e, g) in d.iter().zip(&truth.data) {
                    if *e > 0.0 && *g > 0.0 {
                        px += 1;
                        bad += ((e - g).abs() > 0.05 * g) as usize;
                    }
                }
                (px, bad)
            };
            let (px0, bad0) = wrong(&sparse.data);
            let edges = depth_edges(&truth.data, truth.width, truth.height, EDGE_STEP, EDGE_RADIUS);
            raw.add(&sparse, &truth, &edges);
            let before = sparse.data.clone();
            let removed = filter.apply(&mut sparse);
            filtered.add(&sparse, &truth, &edges);
            let (px1, bad1) = wrong(&sparse.data);
            let removed_right = (0..before.len())
                .filter(|&i| before[i] > 0.0 && sparse.data[i] == 0.0 && truth.data[i] > 0.0)
                .filter(|&i| (before[i] - truth.data[i]).abs() <= 0.05 * truth.data[i])
                .count();
            t.lidar_pixels += px0 as f64;
            t.lidar_wrong += 100.0 * bad0 as f64 / px0.max(1) as f64;
            t.lidar_wrong_filtered += 100.0 * bad1 as f64 / px1.max(1) as f64;
            t.filter_removed += removed as f64;
            t.filter_removed_right += removed_right as f64;
            let (a, n) = abs_rel(&sparse.data, &truth.data);
            li_ar += a;
            li_n += n;
            t.frames += 1;
        }
    }
    let n = t.frames.max(1) as f64;
    t.stereo_bad2 /= n;
    t.stereo_density /= n;
    t.lidar_pixels /= n;
    t.lidar_wrong /= n;
    t.lidar_wrong_filtered /= n;
    t.filter_removed /= n;
    t.filter_removed_right /= n;
    t.stereo_abs_rel = st_ar / st_n.max(1) as f64;
    t.stereo_abs_rel_by_range = by_range.map(|(a, n)| if n > 0 { a / n as f64 } else { f64::NAN });
    t.lidar_abs_rel = li_ar / li_n.max(1) as f64;
    (t.lidar, t.lidar_filtered) = (raw.finish(), filtered.finish());
    Ok(t)
}
