//! Launchers for shaders/resample.wgsl (channels last).

use anyhow::{bail, Result};
use bytemuck::{Pod, Zeroable};

use super::{ensure_shape, ensure_u32, flag, grid_1d};
use crate::gpu::{Gpu, KernelKey, Tensor, Texture};

#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable)]
struct Params {
    batch: u32,
    in_h: u32,
    in_w: u32,
    out_h: u32,
    out_w: u32,
    channels: u32,
    align_corners: u32,
    accumulate: u32,
    total: u32,
    inv_scale_h: f32,
    inv_scale_w: f32,
    row0: u32,
    out_rows: u32,
    in_row0: u32,
    in_rows: u32,
}

/// The rows of a resize's input that a tensor holds where it is not the whole input: rows
/// `first` .. `first` + the tensor's height of an input `height` rows tall (the rows one band of
/// the output reads, where the whole input would exceed a buffer binding).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct InputRows {
    pub height: usize,
    pub first: usize,
}

/// Input rows [first, end) that output rows row0 .. row0 + rows of an in_h -> out_h bilinear
/// resize read, with a row of margin either side for the f32 rounding of the source coordinate.
pub fn bilinear_input_rows(in_h: usize, out_h: usize, row0: usize, rows: usize, align_corners: bool) -> (usize, usize) {
    let src = |y: usize| {
        if align_corners {
            if out_h <= 1 {
                0.0
            } else {
                y as f64 * (in_h - 1) as f64 / (out_h - 1) as f64
            }
        } else {
            (in_h as f64 / out_h as f64 * (y as f64 + 0.5) - 0.5).max(0.0)
        }
    };
    let first = (src(row0).floor() as usize).saturating_sub(1);
    let last = src(row0 + rows.max(1) - 1).floor() as usize + 2;
    (first.min(in_h - 1), (last + 1).min(in_h))
}

fn nhwc(what: &str, x: &Tensor) -> Result<[usize; 4]> {
    match x.shape() {
        [b, h, w, c] if *h > 0 && *w > 0 => Ok([*b, *h, *w, *c]),
        s => bail!("{what}: expected a [B, H, W, C] tensor, got {:?}", s),
    }
}

#[allow(clippy::too_many_arguments)]
fn params(
    i: [usize; 4],
    oh: usize,
    ow: usize,
    align_corners: bool,
    accumulate: bool,
    total: usize,
    inv: (f32, f32),
) -> Result<Params> {
    Ok(Params {
        batch: i[0] as u32,
        in_h: i[1] as u32,
        in_w: i[2] as u32,
        out_h: oh as u32,
        out_w: ow as u32,
        channels: i[3] as u32,
        align_corners: flag(align_corners),
        accumulate: flag(accumulate),
        // The elements the kernel computes, one per invocation: the output's for a forward pass
        // (which may be smaller than the input: a band, a downsampling), the input's for the
        // backward.
        total: ensure_u32("resize", total)?,
        inv_scale_h: inv.0,
        inv_scale_w: inv.1,
        row0: 0,
        out_rows: oh as u32,
        in_row0: 0,
        in_rows: i[1] as u32,
    })
}

/// The forward's parameters for output rows row0 .. row0 + rows, from x holding `input`'s rows
/// (the whole input where None); an error where x does not hold every row the band reads.
#[allow(clippy::too_many_arguments)]
fn band_params(
    x: &Tensor,
    input: Option<InputRows>,
    out_h: usize,
    out_w: usize,
    row0: usize,
    rows: usize,
    align_corners: bool,
    total: usize,
) -> Result<Params> {
    let i = nhwc("resize_bilinear", x)?;
    if out_h == 0 || out_w == 0 || rows == 0 || row0 + rows > out_h {
        bail!("resize_bilinear: rows {row0}..{} of an output of size {out_h}x{out_w}", row0 + rows);
    }
    let band = input.unwrap_or(InputRows { height: i[1], first: 0 });
    let (need0, need1) = bilinear_input_rows(band.height, out_h, row0, rows, align_corners);
    let holds = band.first..band.first + i[1];
    // Whole inputs hold every row; a band must hold what its output rows read.
    if band.first + i[1] > band.height || (input.is_some() && (need0 < holds.start || need1 > holds.end)) {
        bail!(
            "resize_bilinear: output rows {row0}..{} read input rows {need0}..{need1}, but x holds rows {}..{} of {}",
            row0 + rows,
            holds.start,
            holds.end,
            band.height
        );
    }
    let full = [i[0], band.height, i[2], i[3]];
    Ok(Params {
        row0: row0 as u32,
        out_rows: rows as u32,
        in_row0: band.first as u32,
        in_rows: i[1] as u32,
        ..params(full, out_h, out_w, align_corners, false, total, (0.0, 0.0))?
    })
}

/// Bilinear resize to (out_h, out_w), as torch.nn.functional.interpolate(mode="bilinear").
pub fn resize_bilinear_forward(
    gpu: &Gpu,
    x: &Tensor,
    out_h: usize,
    out_w: usize,
    align_corners: bool,
) -> Result<Tensor> {
    resize_bilinear_rows_forward(gpu, x, None, out_h, out_w, 0, out_h, align_corners)
}

/// Rows row0 .. row0 + rows of the (out_h, out_w) bilinear resize, [B, rows, out_w, C]: one band
/// of a resize whose whole output would not fit one buffer binding. x is the whole input, or
/// the rows `input` says of it (which must hold every row the band reads).
#[allow(clippy::too_many_arguments)]
pub fn resize_bilinear_rows_forward(
    gpu: &Gpu,
    x: &Tensor,
    input: Option<InputRows>,
    out_h: usize,
    out_w: usize,
    row0: usize,
    rows: usize,
    align_corners: bool,
) -> Result<Tensor> {
    let i = nhwc("resize_bilinear", x)?;
    let total = i[0] * rows * out_w * i[3];
    let p = band_params(x, input, out_h, out_w, row0, rows, align_corners, total)?;
    let y = gpu.empty(&[i[0], rows, out_w, i[3]])?;
    if i[3].is_multiple_of(4) {
        gpu.dispatch(
            &KernelKey::new("resample", "resize_bilinear_forward_vec4"),
            bytemuck::bytes_of(&p),
            &[x.ro(3), y.rw(4)],
            grid_1d(y.numel() / 4, 64),
        )?;
        return Ok(y);
    }
    gpu.dispatch(
        &KernelKey::new("resample", "resize_bilinear_forward"),
        bytemuck::bytes_of(&p),
        &[x.ro(1), y.rw(2)],
        grid_1d(y.numel(), 64),
    )?;
    Ok(y)
}

/// Rows row0 .. row0 + rows of the (out_h, out_w) bilinear resize stored into `tex` as a
/// convolution's staged input (texel (x*C/4 + c4, b*rows + y) = channels 4c4.. of output pixel
/// (b, y, x)); C a multiple of 4, and `tex` exactly that size. x as for
/// `resize_bilinear_rows_forward`.
#[allow(clippy::too_many_arguments)]
pub(crate) fn resize_bilinear_rows_into_texture(
    gpu: &Gpu,
    x: &Tensor,
    input: Option<InputRows>,
    out_h: usize,
    out_w: usize,
    row0: usize,
    rows: usize,
    align_corners: bool,
    tex: &Texture,
) -> Result<()> {
    let i = nhwc("resize_bilinear", x)?;
    let want = ((out_w * i[3] / 4) as u32, (i[0] * rows) as u32);
    if out_h == 0 || out_w == 0 || rows == 0 || row0 + rows > out_h || !i[3].is_multiple_of(4) || tex.size() != want {
        bail!(
            "resize_bilinear: rows {row0}..{} of a {out_h}x{out_w} resize of {:?} cannot fill a {:?} texture",
            row0 + rows,
            x.shape(),
            tex.size()
        );
    }
    if resize_x4_fits(i[2], out_w, align_corners) {
        // Whole groups of four output pixels a row (the last group's extra pixels are not stored).
        let total = i[0] * rows * out_w.div_ceil(4) * 4 * i[3];
        let p = band_params(x, input, out_h, out_w, row0, rows, align_corners, total)?;
        return gpu.dispatch(
            &KernelKey::new("resample", "resize_bilinear_forward_texture_x4"),
            bytemuck::bytes_of(&p),
            &[x.ro(3), tex.storage(5)],
            grid_1d(total / 16, 64),
        );
    }
    let total = i[0] * rows * out_w * i[3];
    let p = band_params(x, input, out_h, out_w, row0, rows, align_corners, total)?;
    gpu.dispatch(
        &KernelKey::new("resample", "resize_bilinear_forward_texture"),
        bytemuck::bytes_of(&p),
        &[x.ro(3), tex.storage(5)],
        grid_1d(total / 4, 64),
    )
}

/// Whether `resize_bilinear_forward_texture_x4` takes a resize from `in_w` to `out_w` columns: the
/// taps of four consecutive output pixels lie in four input columns where the source step is at
/// most 2/3 (every upsampling by 1.5 or more, as all of the DPT head's). 0.6 leaves the float
/// arithmetic of the taps room: the span is then at most floor(frac + 1.8) + 1 <= 3 columns past
/// the first.
pub fn resize_x4_fits(in_w: usize, out_w: usize, align_corners: bool) -> bool {
    let step = match (align_corners, out_w) {
        (true, 0 | 1) => return false,
        (true, _) => (in_w - 1) as f64 / (out_w - 1) as f64,
        (false, _) => in_w as f64 / out_w as f64,
    };
    step <= 0.6
}

/// Writes (or adds) dx [B, H, W, C] from dy [B, OH, OW, C].
pub fn resize_bilinear_backward(
    gpu: &Gpu,
    dy: &Tensor,
    dx: &Tensor,
    align_corners: bool,
    accumulate: bool,
) -> Result<()> {
    let i = nhwc("resize_bilinear_backward dx", dx)?;
    let o = nhwc("resize_bilinear_backward dy", dy)?;
    ensure_shape("resize_bilinear_backward dy", dy, &[i[0], o[1], o[2], i[3]])?;
    let p = params(i, o[1], o[2], align_corners, accumulate, dx.numel(), (0.0, 0.0))?;
    if i[3].is_multiple_of(4) {
        return gpu.dispatch(
            &KernelKey::new("resample", "resize_bilinear_backward_vec4"),
            bytemuck::bytes_of(&p),
            &[dy.ro(3), dx.rw(4)],
            grid_1d(dx.numel() / 4, 64),
        );
    }
    gpu.dispatch(
        &KernelKey::new("resample", "resize_bilinear_backward"),
        bytemuck::bytes_of(&p),
        &[dy.ro(1), dx.rw(2)],
        grid_1d(dx.numel(), 64),
    )
}

/// Bicubic resize (A = -0.75, align_corners false) with explicit source steps per output pixel:
/// PyTorch's `interpolate(scale_factor=s)` uses 1/s, a `size=` call uses in/out.
pub fn resize_bicubic_forward(
    gpu: &Gpu,
    x: &Tensor,
    out_h: usize,
    out_w: usize,
    inv_scale_h: f32,
    inv_scale_w: f32,
) -> Result<Tensor> {
    let i = nhwc("resize_bicubic", x)?;
    if out_h == 0 || out_w == 0 {
        bail!("resize_bicubic: output size {out_h}x{out_w} is empty");
    }
    let y = gpu.empty(&[i[0], out_h, out_w, i[3]])?;
    let p = params(i, out_h, out_w, false, false, y.numel(), (inv_scale_h, inv_scale_w))?;
    gpu.dispatch(
        &KernelKey::new("resample", "resize_bicubic_forward"),
        bytemuck::bytes_of(&p),
        &[x.ro(1), y.rw(2)],
        grid_1d(y.numel(), 64),
    )?;
    Ok(y)
}
