//! NumPy arrays to the engine's images, depth maps, points and matrices, and depth maps back.
//! Any strides are taken (an OpenCV frame flipped to RGB with `[..., ::-1]` is a view with a
//! negative stride); each value is read in logical order.

use glam::DMat4;
use numpy::ndarray::ArrayViewD;
use numpy::{PyArray1, PyArray2, PyArrayMethods, PyReadonlyArrayDyn};
use pyo3::exceptions::{PyTypeError, PyValueError};
use pyo3::prelude::*;

use odgpu::io::depth_files::DepthMap;
use odgpu::io::image::RgbImage;

/// The array's values as f64 and its shape, for the element types a user passes.
fn values(obj: &Bound<'_, PyAny>, what: &str, kinds: &str) -> PyResult<(Vec<f64>, Vec<usize>, Scale)> {
    fn read<T: numpy::Element + Copy + Into<f64>>(a: ArrayViewD<'_, T>) -> (Vec<f64>, Vec<usize>) {
        (a.iter().map(|&v| v.into()).collect(), a.shape().to_vec())
    }
    if let Ok(a) = obj.extract::<PyReadonlyArrayDyn<'_, u8>>() {
        let (v, s) = read(a.as_array());
        return Ok((v, s, Scale::Max(255.0)));
    }
    if let Ok(a) = obj.extract::<PyReadonlyArrayDyn<'_, u16>>() {
        let (v, s) = read(a.as_array());
        return Ok((v, s, Scale::Max(65535.0)));
    }
    if let Ok(a) = obj.extract::<PyReadonlyArrayDyn<'_, f32>>() {
        let (v, s) = read(a.as_array());
        return Ok((v, s, Scale::Float));
    }
    if let Ok(a) = obj.extract::<PyReadonlyArrayDyn<'_, f64>>() {
        let (v, s) = read(a.as_array());
        return Ok((v, s, Scale::Float));
    }
    let dtype = obj.getattr("dtype").map(|d| d.to_string()).unwrap_or_else(|_| {
        format!("a {} (not a NumPy array)", obj.get_type().name().map(|n| n.to_string()).unwrap_or_default())
    });
    Err(PyTypeError::new_err(format!("{what}: expected a NumPy array of {kinds}, got {dtype}")))
}

#[derive(Clone, Copy)]
enum Scale {
    /// An integer image: divide by the type's maximum.
    Max(f64),
    /// A float image: RGB in [0, 1] already.
    Float,
}

/// An HxWx3 RGB image (HxW grey and HxWx4 RGBA too, as the CLI reads such files: grey
/// replicated, alpha dropped), uint8, uint16 or float in [0, 1].
pub fn image_from_array(obj: &Bound<'_, PyAny>, what: &str) -> PyResult<RgbImage> {
    let (v, shape, scale) = values(obj, what, "uint8, uint16, float32 or float64")?;
    let (h, w, c) = match shape[..] {
        [h, w] => (h, w, 1),
        [h, w, c] if [1, 3, 4].contains(&c) => (h, w, c),
        _ => {
            return Err(PyValueError::new_err(format!(
                "{what}: expected an HxWx3 RGB image (or HxW grey, HxWx4 RGBA), got shape {shape:?}"
            )))
        }
    };
    if h == 0 || w == 0 {
        return Err(PyValueError::new_err(format!("{what}: the image is empty ({h}x{w})")));
    }
    if let Scale::Float = scale {
        if let Some(bad) = v.iter().find(|x| !(x.is_finite() && (-1e-6..=1.0 + 1e-6).contains(*x))) {
            return Err(PyValueError::new_err(format!(
                "{what}: a float image is RGB in [0, 1], and this one holds {bad} (a 0-255 image: pass it as uint8 \
                 or divide by 255)"
            )));
        }
    }
    let max = match scale {
        Scale::Max(m) => m,
        Scale::Float => 1.0,
    };
    let mut data = Vec::with_capacity(h * w * 3);
    for px in v.chunks_exact(c) {
        let rgb = match c {
            1 => [px[0]; 3],
            _ => [px[0], px[1], px[2]],
        };
        // As the image crate makes f32 of an 8-bit file: v / 255 in f32.
        data.extend(rgb.iter().map(|&x| (x as f32) / max as f32));
    }
    Ok(RgbImage { width: w, height: h, data })
}

/// An HxW depth map (metres; 0 or non-finite = unknown), any float or integer type.
pub fn depth_from_array(obj: &Bound<'_, PyAny>, what: &str) -> PyResult<DepthMap> {
    let (v, shape, _) = values(obj, what, "float32, float64, uint8 or uint16 depth")?;
    let [h, w] = shape[..] else {
        return Err(PyValueError::new_err(format!("{what}: expected an HxW depth map, got shape {shape:?}")));
    };
    let data = v.iter().map(|&x| if x.is_finite() { x as f32 } else { 0.0 }).collect();
    Ok(DepthMap { width: w, height: h, data })
}

pub fn depth_to_array(py: Python<'_>, d: DepthMap) -> PyResult<Bound<'_, PyArray2<f32>>> {
    Ok(PyArray1::from_vec(py, d.data).reshape([d.height, d.width])?)
}

/// Nx4 (x, y, z, reflectance) or Nx3 points.
pub fn points_from_array(obj: &Bound<'_, PyAny>) -> PyResult<Vec<[f32; 4]>> {
    let (v, shape, _) = values(obj, "points", "float32 or float64 points")?;
    let c = match shape[..] {
        [_, c] if c == 3 || c == 4 => c,
        _ => return Err(PyValueError::new_err(format!("points: expected an Nx4 or Nx3 array, got shape {shape:?}"))),
    };
    if v.iter().any(|x| !x.is_finite()) {
        return Err(PyValueError::new_err("points: holds a non-finite coordinate"));
    }
    Ok(v.chunks_exact(c)
        .map(|p| [p[0] as f32, p[1] as f32, p[2] as f32, if c == 4 { p[3] as f32 } else { 0.0 }])
        .collect())
}

/// A 3x4 or 4x4 projection matrix (row-major as written), as a DMat4.
pub fn matrix_from_array(obj: &Bound<'_, PyAny>) -> PyResult<DMat4> {
    let (v, shape, _) = values(obj, "proj", "float64 or float32")?;
    let rows = match shape[..] {
        [r, 4] if r == 3 || r == 4 => r,
        _ => return Err(PyValueError::new_err(format!("proj: expected a 3x4 or 4x4 matrix, got shape {shape:?}"))),
    };
    let mut m = [0f64; 16];
    m[..rows * 4].copy_from_slice(&v);
    if rows == 3 {
        m[12..].copy_from_slice(&[0.0, 0.0, 0.0, 1.0]);
    }
    // glam is column-major: the transpose of the row-major rows.
    Ok(DMat4::from_cols_array(&m).transpose())
}
