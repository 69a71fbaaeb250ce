//! The `odgpu` Python module: the engine of the repository's root crate, called with NumPy
//! arrays instead of files. Nothing is computed here that the crate does not compute for the
//! CLI: the same image rule, network, mean canonical camera, stereo matcher, projection and
//! metrics, so a depth from Python equals `odgpu infer`'s for the same model and image.
//!
//! The GPU objects are not thread-safe, and Python may call from any thread. So one worker thread
//! per adapter owns its `Gpu` and the models loaded on it; a call sends it a job and waits for
//! the answer with the GIL released, so other Python threads run meanwhile.

mod arrays;
mod worker;

use std::path::PathBuf;

use numpy::{PyArray2, PyArrayMethods};
use pyo3::exceptions::PyValueError;
use pyo3::prelude::*;
use pyo3::types::PyDict;

use odgpu::eval::{evaluate, Crop};
use odgpu::io::depth_files::DepthMap;
use odgpu::lidar::occlusion::OcclusionFilter;
use odgpu::lidar::project::{project as project_clouds, Cloud, ProjectOptions};
use odgpu::model::load::LoadOptions;
use odgpu::stereo::{disparity_to_depth, grey, sgm, SgmParams};

use arrays::{depth_from_array, depth_to_array, image_from_array, matrix_from_array, points_from_array};
use worker::Worker;

pyo3::create_exception!(
    odgpu,
    OdgpuError,
    pyo3::exceptions::PyException,
    "An error of the odgpu engine (a file that cannot be read, a model that does not load, no \
     GPU adapter); the message is the one the odgpu command line prints."
);

/// An engine error as a Python exception, with the whole chain of causes as the CLI prints it.
pub(crate) fn engine_error(e: anyhow::Error) -> PyErr {
    OdgpuError::new_err(format!("{e:#}"))
}

/// A depth model on a GPU adapter: Depth Anything V2 or an odgpu checkpoint, as `odgpu infer
/// --model` loads it.
#[pyclass(frozen, module = "odgpu")]
struct Model {
    worker: std::sync::Arc<Worker>,
    id: u64,
    path: PathBuf,
    metric: bool,
    input_size: usize,
    f_mean: Option<f64>,
    description: String,
}

/// Per image of a batch: one focal length for all, or one each (None: no rescaling).
fn focals(focal: Option<&Bound<'_, PyAny>>, n: usize) -> PyResult<Vec<Option<f64>>> {
    let Some(f) = focal.filter(|f| !f.is_none()) else {
        return Ok(vec![None; n]);
    };
    if let Ok(v) = f.extract::<f64>() {
        return Ok(vec![Some(v); n]);
    }
    let each: Vec<Option<f64>> = f
        .extract()
        .map_err(|_| PyValueError::new_err("focal: a number, or a list with one number (or None) per image"))?;
    if each.len() != n {
        return Err(PyValueError::new_err(format!("focal: {} values for {n} images", each.len())));
    }
    Ok(each)
}

#[pymethods]
impl Model {
    /// Loads `path` (a .safetensors or .pth checkpoint, or a Hugging Face folder) onto `adapter`
    /// (an index or part of a name, as `odgpu info` lists them; default: ODGPU_ADAPTER or the
    /// first GPU). `input_size` is the network input's lower bound (default: the short side of
    /// the crop an odgpu checkpoint was trained on, else 518, as `odgpu infer`). `precision`
    /// "f16" holds the weights and staged operands in 16 bits, as `odgpu infer --precision f16`.
    #[new]
    #[pyo3(signature = (path, adapter=None, input_size=None, max_depth=None, relative=false, f_mean=None, preset=None, precision="f32"))]
    fn new(
        py: Python<'_>,
        path: PathBuf,
        adapter: Option<String>,
        input_size: Option<usize>,
        max_depth: Option<f32>,
        relative: bool,
        f_mean: Option<f64>,
        preset: Option<String>,
        precision: &str,
    ) -> PyResult<Model> {
        let precision = odgpu::gpu::Precision::parse(precision).map_err(|e| PyValueError::new_err(format!("{e:#}")))?;
        let worker = Worker::for_adapter(py, adapter, precision)?;
        let opts = LoadOptions { preset, max_depth, relative, f_mean, head_seed: 0 };
        let file = path.clone();
        let (id, metric, input_size, f_mean, description) = worker.run(py, move |gpu, models| {
            let (p, opened) = odgpu::infer::Predictor::open(gpu, &file, &opts, input_size)?;
            let mut description = opened.description;
            if opened.fresh_head {
                description.push_str(" (the depth is meaningless until the head is trained)");
            }
            let size = p.input_size;
            let (metric, f_mean) = (p.is_metric(), p.model.cfg.f_mean);
            Ok((models.insert(p), metric, size, f_mean, description))
        })?;
        Ok(Model { worker, id, path, metric, input_size, f_mean, description })
    }

    /// Depth of one image: an HxWx3 RGB array (uint8, uint16, or float in [0, 1]; HxW grey and
    /// HxWx4 with alpha are taken too). OpenCV's BGR: pass `frame[..., ::-1]`. With the camera's
    /// `focal` length in pixels (at this image's size), a metric model's depth is in metres of
    /// this camera (D = f / f_mean x the canonical depth); without, it is in the model's mean
    /// canonical camera. Returns an HxW float32 array.
    #[pyo3(signature = (image, focal=None))]
    fn infer<'py>(
        &self,
        py: Python<'py>,
        image: &Bound<'py, PyAny>,
        focal: Option<f64>,
    ) -> PyResult<Bound<'py, PyArray2<f32>>> {
        let mut out = self.infer_images(py, vec![image_from_array(image, "image")?], vec![focal])?;
        Ok(out.remove(0))
    }

    /// Depth of several images (as `infer`), in order; `focal` is one number for all, or a list
    /// with one per image.
    #[pyo3(signature = (images, focal=None))]
    fn infer_batch<'py>(
        &self,
        py: Python<'py>,
        images: Vec<Bound<'py, PyAny>>,
        focal: Option<&Bound<'py, PyAny>>,
    ) -> PyResult<Vec<Bound<'py, PyArray2<f32>>>> {
        let imgs = images
            .iter()
            .enumerate()
            .map(|(i, a)| image_from_array(a, &format!("images[{i}]")))
            .collect::<PyResult<Vec<_>>>()?;
        let f = focals(focal, imgs.len())?;
        self.infer_images(py, imgs, f)
    }

    /// Whether the depth is in metres (else relative, as Depth Anything V2's relative models).
    #[getter]
    fn is_metric(&self) -> bool {
        self.metric
    }

    /// The network input's lower bound.
    #[getter]
    fn input_size(&self) -> usize {
        self.input_size
    }

    /// The focal length of the model's mean canonical camera (None: the model has none).
    #[getter]
    fn f_mean(&self) -> Option<f64> {
        self.f_mean
    }

    /// The adapter the model runs on.
    #[getter]
    fn adapter(&self) -> String {
        self.worker.adapter_name.clone()
    }

    fn __repr__(&self) -> String {
        format!(
            "odgpu.Model({:?}) on {}: {}",
            self.path.display().to_string(),
            self.worker.adapter_name,
            self.description
        )
    }
}

impl Model {
    fn infer_images<'py>(
        &self,
        py: Python<'py>,
        images: Vec<odgpu::io::image::RgbImage>,
        focals: Vec<Option<f64>>,
    ) -> PyResult<Vec<Bound<'py, PyArray2<f32>>>> {
        let id = self.id;
        let depths = self.worker.run(py, move |_, models| {
            let p = models.get(id)?;
            images.iter().zip(focals).map(|(img, f)| Ok(p.predict(img, f)?.depth)).collect::<anyhow::Result<Vec<_>>>()
        })?;
        depths.into_iter().map(|d| depth_to_array(py, d)).collect()
    }
}

impl Drop for Model {
    fn drop(&mut self) {
        self.worker.forget(self.id);
    }
}

/// Dense disparity of a rectified pair by semi-global matching on the GPU, as `odgpu stereo`:
/// images as in `Model.infer`, of one size. With `focal` (pixels) and `baseline` (metres) the
/// result is depth in metres, f B / (d + doffs); otherwise disparity in pixels. 0 = no match.
#[pyfunction]
#[pyo3(signature = (left, right, max_disp=64, focal=None, baseline=None, doffs=0.0, p1=10, p2=120, paths=8, uniqueness=5, subpixel=true, lr_check=true, median=true, adapter=None))]
fn stereo<'py>(
    py: Python<'py>,
    left: &Bound<'py, PyAny>,
    right: &Bound<'py, PyAny>,
    max_disp: usize,
    focal: Option<f64>,
    baseline: Option<f64>,
    doffs: f64,
    p1: u32,
    p2: u32,
    paths: usize,
    uniqueness: u32,
    subpixel: bool,
    lr_check: bool,
    median: bool,
    adapter: Option<String>,
) -> PyResult<Bound<'py, PyArray2<f32>>> {
    let (l, r) = (image_from_array(left, "left")?, image_from_array(right, "right")?);
    if (l.width, l.height) != (r.width, r.height) {
        return Err(PyValueError::new_err(format!(
            "left is {}x{} and right {}x{} (WxH): a rectified pair has one size",
            l.width, l.height, r.width, r.height
        )));
    }
    let calib = match (focal, baseline) {
        (Some(f), Some(b)) if f > 0.0 && b > 0.0 => Some((f, b)),
        (None, None) => None,
        _ => return Err(PyValueError::new_err("give focal (pixels) and baseline (metres) together, both positive")),
    };
    let params = SgmParams { max_disp, p1, p2, paths, uniqueness, subpixel, lr_check, median };
    let worker = Worker::for_adapter(py, adapter, odgpu::gpu::Precision::F32)?;
    let d = worker.run(py, move |gpu, _| {
        let disp = sgm(gpu, &grey(&l), &grey(&r), l.width, l.height, &params)?;
        Ok(match calib {
            Some((f, b)) => disparity_to_depth(&disp, f, b, doffs),
            None => disp,
        })
    })?;
    depth_to_array(py, d)
}

/// Sparse depth of LiDAR points in the camera, as `odgpu project`: `points` is an Nx4 (x, y, z,
/// reflectance; Nx3 too) array in the LiDAR's frame (KITTI Velodyne axes). The camera is a
/// KITTI raw calibration folder `calib` (its camera `cam`), or `proj` (a 3x4 or 4x4 matrix
/// P_rect x LiDAR->camera) with `width` and `height`. The nearest point wins a pixel; 0 = none.
#[pyfunction]
#[pyo3(signature = (points, calib=None, cam=2, proj=None, width=None, height=None, min_range=0.0, max_range=f64::INFINITY, front_only=true, occlusion_filter=false, occlusion_radius=4, occlusion_margin=0.1))]
fn project<'py>(
    py: Python<'py>,
    points: &Bound<'py, PyAny>,
    calib: Option<PathBuf>,
    cam: usize,
    proj: Option<&Bound<'py, PyAny>>,
    width: Option<usize>,
    height: Option<usize>,
    min_range: f64,
    max_range: f64,
    front_only: bool,
    occlusion_filter: bool,
    occlusion_radius: usize,
    occlusion_margin: f64,
) -> PyResult<Bound<'py, PyArray2<f32>>> {
    if !(min_range >= 0.0 && max_range > min_range) {
        return Err(PyValueError::new_err(format!(
            "min_range {min_range} / max_range {max_range}: need 0 <= min < max"
        )));
    }
    let pts = points_from_array(points)?;
    let (matrix, w, h) = match (calib, proj) {
        (Some(dir), None) => {
            let c = odgpu::io::calib::KittiCalib::read(&dir, cam).map_err(engine_error)?;
            (c.velo_to_image(), width.unwrap_or(c.cam.width), height.unwrap_or(c.cam.height))
        }
        (None, Some(m)) => {
            let (Some(w), Some(h)) = (width, height) else {
                return Err(PyValueError::new_err("with proj, give the image's width and height"));
            };
            (matrix_from_array(m)?, w, h)
        }
        _ => return Err(PyValueError::new_err("give the camera: calib (a KITTI calibration folder) or proj")),
    };
    if w == 0 || h == 0 {
        return Err(PyValueError::new_err("width and height must be positive"));
    }
    let opts = ProjectOptions { min_range, max_range };
    let mut depth = py.detach(|| project_clouds(&[Cloud { points: &pts, proj: matrix, front_only }], w, h, &opts).0);
    if occlusion_filter {
        OcclusionFilter { radius: occlusion_radius, margin: occlusion_margin }.apply(&mut depth);
    }
    depth_to_array(py, depth)
}

/// The depth metrics of `pred` against `gt` (HxW arrays of metres; gt 0 or non-finite =
/// unknown), as `odgpu eval`: the pixels with min_depth < gt < max_depth in the crop ("none",
/// "garg" or "eigen") are scored, predictions clamped to [min_depth, max_depth]. A dict of d1,
/// d2, d3, abs_rel, sq_rel, rmse, rmse_log, log10 and silog.
#[pyfunction]
#[pyo3(signature = (pred, gt, min_depth=1e-3, max_depth=80.0, crop="none"))]
fn metrics<'py>(
    py: Python<'py>,
    pred: &Bound<'py, PyAny>,
    gt: &Bound<'py, PyAny>,
    min_depth: f64,
    max_depth: f64,
    crop: &str,
) -> PyResult<Bound<'py, PyDict>> {
    if !(min_depth > 0.0 && max_depth > min_depth) {
        return Err(PyValueError::new_err(format!(
            "min_depth {min_depth} / max_depth {max_depth}: need 0 < min < max"
        )));
    }
    let crop: Crop = crop.parse().map_err(PyValueError::new_err)?;
    let (p, g) = (depth_from_array(pred, "pred")?, depth_from_array(gt, "gt")?);
    if (p.width, p.height) != (g.width, g.height) {
        return Err(PyValueError::new_err(format!(
            "pred is {}x{} and gt {}x{} (HxW): they must be one size",
            p.height, p.width, g.height, g.width
        )));
    }
    let m = evaluate(&p, &g, min_depth, max_depth, crop)
        .ok_or_else(|| PyValueError::new_err("gt has no valid pixel in the range and crop"))?;
    let d = PyDict::new(py);
    for (k, v) in odgpu::eval::Metrics::NAMES.iter().zip(m.values()) {
        d.set_item(k, v)?;
    }
    Ok(d)
}

/// An image file (PNG or JPEG, any bit depth) as odgpu reads it: HxWx3 float32 RGB in [0, 1],
/// turned by its EXIF orientation as a viewer shows it (and OpenCV's imread reads it), unless
/// `ignore_orientation`.
#[pyfunction]
#[pyo3(signature = (path, ignore_orientation=false))]
fn read_image<'py>(
    py: Python<'py>,
    path: PathBuf,
    ignore_orientation: bool,
) -> PyResult<Bound<'py, numpy::PyArray3<f32>>> {
    use odgpu::io::image::Orientation;
    let orientation = if ignore_orientation { Orientation::AsStored } else { Orientation::AsShown };
    let img = odgpu::io::image::load_rgb_oriented(&path, orientation).map_err(engine_error)?;
    let a = numpy::PyArray1::from_vec(py, img.data);
    Ok(a.reshape([img.height, img.width, 3])?)
}

/// A depth file (.npy, KITTI 16-bit .png, .pfm) as an HxW float32 array in metres (0 = none).
#[pyfunction]
fn read_depth<'py>(py: Python<'py>, path: PathBuf) -> PyResult<Bound<'py, PyArray2<f32>>> {
    let d: DepthMap = odgpu::io::depth_files::read_depth_map(&path).map_err(engine_error)?;
    depth_to_array(py, d)
}

/// The adapters Vulkan offers, as `odgpu info` lists them: (index, name, backend, device type).
#[pyfunction]
fn adapters() -> Vec<(usize, String, String, String)> {
    odgpu::gpu::list_adapters().into_iter().map(|a| (a.index, a.name, a.backend, a.device_type)).collect()
}

#[pymodule]
fn _odgpu(m: &Bound<'_, PyModule>) -> PyResult<()> {
    // Before any Vulkan instance: the same quiet start as the CLI's (no XDG_RUNTIME_DIR lines
    // from Mesa's device-select layer on a headless machine).
    odgpu::gpu::disable_device_select_layer();
    m.add("OdgpuError", m.py().get_type::<OdgpuError>())?;
    m.add_class::<Model>()?;
    m.add_function(wrap_pyfunction!(stereo, m)?)?;
    m.add_function(wrap_pyfunction!(project, m)?)?;
    m.add_function(wrap_pyfunction!(metrics, m)?)?;
    m.add_function(wrap_pyfunction!(read_image, m)?)?;
    m.add_function(wrap_pyfunction!(read_depth, m)?)?;
    m.add_function(wrap_pyfunction!(adapters, m)?)?;
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    Ok(())
}
