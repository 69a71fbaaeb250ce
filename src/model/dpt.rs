//! The DPT decoder of Depth Anything V2 (`dpt.py`, `util/blocks.py`), built from `depth_head.*`.
//! Feature maps are channels-last [B, H, W, C].

use anyhow::{bail, Result};

use super::config::{HeadConfig, OutputKind};
use super::params::{Conv2d, ConvTranspose2d, Vb};
use crate::autograd::{ChainStep, Graph, Var};
use crate::gpu::Gpu;
use crate::kernels::conv_chain::ResizeFirst;
use crate::kernels::resample::{bilinear_input_rows, InputRows};
use crate::kernels::{conv2d_subgroup, conv_transpose2d};

/// `resConfUnit{1,2}`: conv2(relu(conv1(relu(x)))) + x, no BatchNorm.
pub struct ResidualConvUnit {
    pub conv1: Conv2d,
    pub conv2: Conv2d,
}

impl ResidualConvUnit {
    pub fn new(vb: &Vb) -> Result<ResidualConvUnit> {
        Ok(ResidualConvUnit {
            conv1: Conv2d::new(&vb.pp("conv1"), 1, 1, true)?,
            conv2: Conv2d::new(&vb.pp("conv2"), 1, 1, true)?,
        })
    }
    pub fn forward(&self, g: &Graph, x: &Var) -> Result<Var> {
        g.conv2d_chain(x, None, &[self.conv1.step(g, true), self.conv2.step(g, true)], Some(x))
    }
}

/// `refinenet{k}`: FeatureFusionBlock with bilinear (align_corners=True) upsampling.
pub struct FeatureFusionBlock {
    pub res_conf_unit1: ResidualConvUnit,
    pub res_conf_unit2: ResidualConvUnit,
    pub out_conv: Conv2d,
}

impl FeatureFusionBlock {
    pub fn new(vb: &Vb) -> Result<FeatureFusionBlock> {
        Ok(FeatureFusionBlock {
            res_conf_unit1: ResidualConvUnit::new(&vb.pp("resConfUnit1"))?,
            res_conf_unit2: ResidualConvUnit::new(&vb.pp("resConfUnit2"))?,
            out_conv: Conv2d::new(&vb.pp("out_conv"), 1, 0, true)?,
        })
    }
    /// out = out_conv(resize(rcu2(x0 + rcu1(x1)))) to `size`, or twice x0's size.
    pub fn forward(&self, g: &Graph, x0: &Var, x1: Option<&Var>, size: Option<(usize, usize)>) -> Result<Var> {
        let out = self.fuse(g, x0, x1)?;
        let (h, w) = size.unwrap_or((2 * out.shape()[1], 2 * out.shape()[2]));
        g.conv2d_chain(&out, Some(ResizeFirst::whole(h, w, true)), &[self.out_conv.step(g, false)], None)
    }

    /// rcu2(x0 + rcu1(x1)): the block before its resize and `out_conv`.
    pub fn fuse(&self, g: &Graph, x0: &Var, x1: Option<&Var>) -> Result<Var> {
        let mut out = x0.clone();
        if let Some(x1) = x1 {
            out = g.add(&out, &self.res_conf_unit1.forward(g, x1)?)?;
        }
        self.res_conf_unit2.forward(g, &out)
    }
}

/// Rows [0, h) in bands of equal height, each computed over a window of the same number of rows
/// (its own with a halo row either side, shifted inwards at the image's edges), at most
/// `max_rows` (at least 3) rows a window: every band's maps then have one size, which the pools
/// hand back from band to band. Yields (first row, end row, window's first row, window rows).
fn bands(h: usize, max_rows: usize) -> impl Iterator<Item = (usize, usize, usize, usize)> {
    let band = h.div_ceil(h.div_ceil(max_rows - 2));
    let window = (band + 2).min(h);
    (0..h).step_by(band).map(move |r0| (r0, (r0 + band).min(h), r0.saturating_sub(1).min(h - window), window))
}

/// The input of a band's resize (align_corners, to `out_h` rows; output rows row0 .. row0 +
/// rows): `x` itself where it fits one buffer binding, else a copy of the rows of it the band
/// reads (vitl at 1036x1036: output_conv1's 592x592x128 map, 171 MiB, is over the 128 MiB of a
/// binding on lavapipe and in the WebGPU defaults). Nothing records here.
fn resize_input(g: &Graph, x: &Var, out_h: usize, row0: usize, rows: usize) -> Result<(Var, Option<InputRows>)> {
    let t = &x.value;
    if t.bytes() <= g.gpu.max_binding_bytes() {
        return Ok((x.clone(), None));
    }
    let (b, h, w, c) = (t.shape()[0], t.shape()[1], t.shape()[2], t.shape()[3]);
    if b != 1 {
        bail!("banded inference takes one image at a time (batch {b})");
    }
    let (first, end) = bilinear_input_rows(h, out_h, row0, rows, true);
    let band = g.gpu.empty(&[1, end - first, w, c])?;
    g.gpu.copy_elements(t, first * w * c, &band, 0, (end - first) * w * c)?;
    Ok((g.constant(band), Some(InputRows { height: h, first })))
}

/// `resize_layers.{i}`: ConvTranspose k4 s4, k2 s2, identity, Conv2d k3 s2 p1.
pub enum Resize {
    Up(ConvTranspose2d),
    Identity,
    Down(Conv2d),
}

impl Resize {
    pub fn forward(&self, g: &Graph, x: &Var) -> Result<Var> {
        match self {
            Resize::Up(c) => c.forward(g, x),
            Resize::Identity => Ok(x.clone()),
            Resize::Down(c) => c.forward(g, x),
        }
    }
}

/// Everything the head computed, for parity checks: the reassembled maps after `layerN_rn`
/// and the fusion outputs path_4 .. path_1.
pub struct HeadOutput {
    /// [B, 14 ph, 14 pw, 1]: metres for metric models, relative values otherwise.
    pub depth: Var,
    /// path_4, path_3, path_2, path_1 (path_1 left out where it was made only in bands:
    /// `DptHead::stage1_and_tail_in_bands`).
    pub paths: Vec<Var>,
}

/// `depth_head`: DPTHead.
pub struct DptHead {
    pub cfg: HeadConfig,
    pub output: OutputKind,
    pub projects: Vec<Conv2d>,
    pub resize_layers: Vec<Resize>,
    /// `scratch.layer{1-4}_rn`.
    pub layer_rn: Vec<Conv2d>,
    /// `scratch.refinenet{1-4}`, index 0 = refinenet1.
    pub refinenet: Vec<FeatureFusionBlock>,
    pub output_conv1: Conv2d,
    /// `scratch.output_conv2.0`, `.2`.
    pub output_conv2_0: Conv2d,
    pub output_conv2_2: Conv2d,
}

impl DptHead {
    pub fn new(vb: &Vb, cfg: &HeadConfig, output: OutputKind) -> Result<DptHead> {
        let projects = (0..4).map(|i| Conv2d::new(&vb.pp("projects").pp(i), 1, 0, true)).collect::<Result<Vec<_>>>()?;
        let rl = vb.pp("resize_layers");
        let resize_layers = vec![
            Resize::Up(ConvTranspose2d::new(&rl.pp(0))?),
            Resize::Up(ConvTranspose2d::new(&rl.pp(1))?),
            Resize::Identity,
            Resize::Down(Conv2d::new(&rl.pp(3), 2, 1, true)?),
        ];
        let s = vb.pp("scratch");
        let layer_rn =
            (1..=4).map(|i| Conv2d::new(&s.pp(format!("layer{i}_rn")), 1, 1, false)).collect::<Result<Vec<_>>>()?;
        let refinenet =
            (1..=4).map(|k| FeatureFusionBlock::new(&s.pp(format!("refinenet{k}")))).collect::<Result<Vec<_>>>()?;
        Ok(DptHead {
            cfg: cfg.clone(),
            output,
            projects,
            resize_layers,
            layer_rn,
            refinenet,
            output_conv1: Conv2d::new(&s.pp("output_conv1"), 1, 1, true)?,
            output_conv2_0: Conv2d::new(&s.pp("output_conv2").pp(0), 1, 1, true)?,
            output_conv2_2: Conv2d::new(&s.pp("output_conv2").pp(2), 1, 0, true)?,
        })
    }

    /// For a model that only infers: stages every convolution weight into the texture the
    /// implicit-im2col kernel reads and frees its buffer (`conv2d_subgroup::hold_weight_as_texture`), as
    /// the encoder does with its GEMM weights, and the transposed convolutions' into their GEMM's
    /// (`conv_transpose2d::hold_weight_as_texture`). Returns the bytes of buffer freed.
    pub fn hold_weights_as_textures(&self, gpu: &Gpu) -> Result<u64> {
        let mut convs: Vec<&Conv2d> = self.projects.iter().chain(&self.layer_rn).collect();
        convs.extend(self.resize_layers.iter().filter_map(|r| match r {
            Resize::Down(c) => Some(c),
            _ => None,
        }));
        for f in &self.refinenet {
            let units = [&f.res_conf_unit1, &f.res_conf_unit2];
            convs.extend(units.iter().flat_map(|u| [&u.conv1, &u.conv2]));
            convs.push(&f.out_conv);
        }
        convs.extend([&self.output_conv1, &self.output_conv2_0, &self.output_conv2_2]);
        let mut freed = 0;
        for c in convs {
            if conv2d_subgroup::hold_weight_as_texture(gpu, &c.weight.value)? {
                freed += c.weight.value.bytes();
            }
        }
        for r in &self.resize_layers {
            if let Resize::Up(t) = r {
                if conv_transpose2d::hold_weight_as_texture(gpu, &t.weight.value)? {
                    freed += t.weight.value.bytes();
                }
            }
        }
        Ok(freed)
    }

    /// taps: four [B, ph*pw, D] token maps; returns depth at (patch ph, patch pw), with the
    /// fusion outputs.
    pub fn forward(&self, g: &Graph, taps: &[Var], ph: usize, pw: usize, patch: usize) -> Result<HeadOutput> {
        self.run(g, taps.to_vec(), ph, pw, patch, true)
    }

    /// The depth alone, from taps the head may free: each map is dropped as soon as the next
    /// stage has read it, so that where nothing records its buffer goes back to the pool for
    /// the maps after it (vits at 518x518: the head's peak of live maps falls from 36.5 to
    /// 16.8 MiB). What `odgpu infer` runs.
    pub fn forward_depth(&self, g: &Graph, taps: Vec<Var>, ph: usize, pw: usize, patch: usize) -> Result<Var> {
        Ok(self.run(g, taps, ph, pw, patch, false)?.depth)
    }

    fn run(&self, g: &Graph, taps: Vec<Var>, ph: usize, pw: usize, patch: usize, keep: bool) -> Result<HeadOutput> {
        let mut rn = Vec::with_capacity(4);
        for (i, t) in taps.into_iter().enumerate() {
            let b = t.shape()[0];
            let d = t.shape()[2];
            let x = g.reshape(&t, &[b, ph, pw, d])?;
            drop(t);
            let x = self.projects[i].forward(g, &x)?;
            let x = self.resize_layers[i].forward(g, &x)?;
            rn.push(Some(self.layer_rn[i].forward(g, &x)?));
        }
        let mut take = |i: usize| rn[i].take().expect("each reassembled map is read once");
        let size = |v: &Var| Some((v.shape()[1], v.shape()[2]));
        let r = &self.refinenet;
        let mut paths = Vec::new();
        let (rn3, rn2) = (take(3), take(2));
        let path4 = r[3].forward(g, &rn3, None, size(&rn2))?;
        drop(rn3);
        let rn1 = take(1);
        let path3 = r[2].forward(g, &path4, Some(&rn2), size(&rn1))?;
        drop(rn2);
        let rn0 = take(0);
        let path2 = r[1].forward(g, &path3, Some(&rn1), size(&rn0))?;
        drop(rn1);
        let fused = r[0].fuse(g, &path2, Some(&rn0))?;
        drop(rn0);
        if keep {
            paths.extend([path4, path3, path2]);
        } else {
            drop((path4, path3, path2));
        }
        let (h, w) = (patch * ph, patch * pw);
        if let Some(depth) = self.stage1_and_tail_in_bands(g, &fused, h, w)? {
            return Ok(HeadOutput { depth, paths });
        }
        let size = (2 * fused.shape()[1], 2 * fused.shape()[2]);
        let path1 = g.conv2d_chain(
            &fused,
            Some(ResizeFirst::whole(size.0, size.1, true)),
            &[r[0].out_conv.step(g, false)],
            None,
        )?;
        drop(fused);
        let out = self.output_conv1.forward(g, &path1)?;
        if keep {
            paths.push(path1);
        }
        let depth = self.output_tail(g, &out, h, w)?;
        Ok(HeadOutput { depth, paths })
    }

    /// Whether path_1 (twice `fused`'s size, `features` channels: 296x296x64 for vits at 518x518,
    /// 22 MB) is made in bands: where nothing records, for one image, and path_1 would exceed
    /// `Gpu::band_bytes` (a band is at least 3 rows). Its bands are the tail's
    /// (`stage1_and_tail_in_bands`): the tail's full-resolution map is always the larger (at
    /// least 196 x features/2 bytes per patch against path_1's 64 x features), so where path_1
    /// is banded the tail is too.
    fn path1_in_bands(&self, g: &Graph, fused: &Var) -> bool {
        let (b, h, w, c) = (fused.shape()[0], 2 * fused.shape()[1], 2 * fused.shape()[2], fused.shape()[3]);
        let out_conv = &self.refinenet[0].out_conv;
        let oc1 = &self.output_conv1;
        let params = [&out_conv.weight, out_conv.bias.as_ref().unwrap(), &oc1.weight, oc1.bias.as_ref().unwrap()];
        let recording = g.records(&[fused]) || params.iter().any(|p| g.records(&[&g.param(p)]));
        let row_bytes = (w * c * 4) as u64;
        let budget = g.gpu.band_bytes();
        !(recording || b != 1 || h as u64 * row_bytes <= budget || budget < 3 * row_bytes)
    }

    /// refinenet1's out_conv and output_conv1, the chain after path_1's resize.
    fn stage1_steps(&self, g: &Graph) -> [ChainStep; 2] {
        [self.refinenet[0].out_conv.step(g, false), self.output_conv1.step(g, false)]
    }

    /// The tail's chain (output_conv2: the 3x3 conv, then ReLU and the 1x1 conv), and the rows a
    /// band's window may take where the tail of a [b, .., .., c] map to (h, w) runs in bands
    /// (None where it runs whole): where nothing records and a full-resolution map would exceed
    /// `Gpu::band_bytes` or one binding.
    fn tail_plan(
        &self,
        g: &Graph,
        b: usize,
        c: usize,
        recording: bool,
        h: usize,
        w: usize,
    ) -> Result<([ChainStep; 2], Option<usize>)> {
        let widest = c.max(self.cfg.head_hidden);
        let row_bytes = (w * widest * 4) as u64;
        let limit = g.gpu.max_binding_bytes();
        let budget = g.gpu.band_bytes();
        let c0 = &self.output_conv2_0;
        let c2 = &self.output_conv2_2;
        let params = [&c0.weight, c0.bias.as_ref().unwrap(), &c2.weight, c2.bias.as_ref().unwrap()];
        let recording = recording || params.iter().any(|p| g.records(&[&g.param(p)]));
        let steps = [c0.step(g, false), c2.step(g, true)];
        let whole_fits = (b * h) as u64 * row_bytes <= limit;
        // Bands take one image at a time: a batch that fits one binding runs whole.
        if recording || (whole_fits && (b > 1 || h as u64 * row_bytes <= budget)) {
            return Ok((steps, None));
        }
        if b != 1 {
            bail!("a {h}x{w} output needs banded inference, which takes one image at a time (batch {b})");
        }
        let max_rows = (budget.max(3 * row_bytes).min(limit) / row_bytes) as usize;
        if max_rows < 3 {
            bail!("a {w}-pixel-wide output row does not fit this device's {} MiB buffer binding", limit >> 20);
        }
        Ok((steps, Some(max_rows)))
    }

    /// output_conv1 and the tail together, in the tail's bands of output rows, where both would
    /// run in bands: each band's rows of output_conv1's output are made from their own window of
    /// path_1 (resize, out_conv and output_conv1 as one chain over the window) and read
    /// straight by the band's resize, so that map (vits at 518x518: 296x296x32, 11 MiB, the
    /// pass's largest buffer, which no free buffer of the pool could serve) is never whole. The
    /// rows where two bands' windows meet are computed for both. None (nothing run) elsewhere.
    fn stage1_and_tail_in_bands(&self, g: &Graph, fused: &Var, h: usize, w: usize) -> Result<Option<Var>> {
        if !self.path1_in_bands(g, fused) {
            return Ok(None);
        }
        let (h1, w1) = (2 * fused.shape()[1], 2 * fused.shape()[2]);
        let c_out = self.output_conv1.weight.value.shape()[3];
        let (tail, Some(max_rows)) = self.tail_plan(g, 1, c_out, false, h, w)? else { return Ok(None) };
        let stage1 = self.stage1_steps(g);
        // output_conv1's rows that each band's resize reads, and around them the window of path_1
        // rows its 3x3 convolution needs (its first and last rows, computed against the window's
        // zero padding, are read only where they are the map's own edge): one height for every
        // band (the largest; shifted inwards at the map's end), so each band's staged maps are
        // the same size and the texture pool hands them back from band to band.
        let reads = |a: usize, window: usize| {
            let (first, end) = bilinear_input_rows(h1, h, a, window, true);
            (first.saturating_sub(1), (end + 1).min(h1))
        };
        let s_rows =
            bands(h, max_rows).map(|(_, _, a, window)| reads(a, window)).map(|(s0, s1)| s1 - s0).max().unwrap_or(0);
        let depth = g.gpu.empty(&[1, h, w, 1])?;
        for (r0, r1, a, window) in bands(h, max_rows) {
            let s0 = reads(a, window).0.min(h1 - s_rows);
            let s1 = s0 + s_rows;
            let (x, input) = resize_input(g, fused, h1, s0, s1 - s0)?;
            let rows = ResizeFirst { out_h: h1, out_w: w1, row0: s0, rows: s1 - s0, align_corners: true, input };
            let out = g.conv2d_chain(&x, Some(rows), &stage1, None)?;
            drop(x);
            let input = Some(InputRows { height: h1, first: s0 });
            let rows = ResizeFirst { out_h: h, out_w: w, row0: a, rows: window, align_corners: true, input };
            let x = g.conv2d_chain(&out, Some(rows), &tail, None)?;
            drop(out);
            let x = self.activate(g, &x)?;
            // Rows of the band that are its own (the others only fed the 3x3 convolution).
            g.gpu.copy_elements(&x.value, (r0 - a) * w, &depth, r0 * w, (r1 - r0) * w)?;
        }
        Ok(Some(g.constant(depth)))
    }

    /// bilinear to (h, w) -> output_conv2 -> sigmoid x max_depth (or ReLU), on `out`
    /// [B, 8ph, 8pw, F/2]. Where nothing records and a full-resolution map would exceed
    /// `Gpu::band_bytes` (4 MiB, never more than one binding), it runs in bands of output rows,
    /// each with one row of halo on either side for the 3x3 convolution: these are the head's
    /// largest maps, and a band's are freed before the next is made.
    fn output_tail(&self, g: &Graph, out: &Var, h: usize, w: usize) -> Result<Var> {
        let (b, c) = (out.shape()[0], out.shape()[3]);
        // The resize, the 3x3 conv, and ReLU then the 1x1 conv: one chain.
        let (steps, max_rows) = self.tail_plan(g, b, c, g.records(&[out]), h, w)?;
        let Some(max_rows) = max_rows else {
            let x = g.conv2d_chain(out, Some(ResizeFirst::whole(h, w, true)), &steps, None)?;
            return self.activate(g, &x);
        };
        let depth = g.gpu.empty(&[1, h, w, 1])?;
        for (r0, r1, a, window) in bands(h, max_rows) {
            let (x, input) = resize_input(g, out, h, a, window)?;
            let rows = ResizeFirst { out_h: h, out_w: w, row0: a, rows: window, align_corners: true, input };
            let x = g.conv2d_chain(&x, Some(rows), &steps, None)?;
            let x = self.activate(g, &x)?;
            // Rows of the band that are its own (the others only fed the 3x3 convolution).
            g.gpu.copy_elements(&x.value, (r0 - a) * w, &depth, r0 * w, (r1 - r0) * w)?;
        }
        Ok(g.constant(depth))
    }

    fn activate(&self, g: &Graph, x: &Var) -> Result<Var> {
        match self.output {
            OutputKind::Metric { max_depth } => g.scale(&g.sigmoid(x)?, max_depth),
            OutputKind::Relative => g.relu(x),
        }
    }
}
