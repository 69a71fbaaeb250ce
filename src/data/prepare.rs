//! Training layers of a sequence folder from its raw data, as the paper prepares KITTI and its
//! orchard data: sparse depth from the LiDARs (through the rig, occlusion-filtered) and, for the
//! dense (KITTI-role) sequences, dense depth from the stereo pair by semi-global matching.

use std::path::Path;

use anyhow::{Context, Result};

use super::dataset::{DENSE, IMAGES, SPARSE};
use crate::gpu::Gpu;
use crate::io::calib::Rig;
use crate::io::depth_files::write_png16;
use crate::io::image::load_rgb;
use crate::lidar::occlusion::OcclusionFilter;
use crate::lidar::project::{project_rig_frame, ProjectOptions};
use crate::stereo::{disparity_to_depth, grey, sgm, SgmParams};

/// Writes `proj_depth/velodyne_raw/image_02` for every frame of `seq` (a folder with rig.txt and
/// velodyne/<lidar>/), and with `dense = Some((gpu, focal, baseline, max_depth))` also
/// `proj_depth/stereo/image_02` from image_02 + image_03. Returns the frame count.
pub fn prepare_sequence(seq: &Path, frames: usize, dense: Option<(&Gpu, f64, f64, f64)>) -> Result<usize> {
    let rig = Rig::read(&seq.join("rig.txt"))?;
    std::fs::create_dir_all(seq.join(SPARSE))
        .with_context(|| format!("cannot create {}", seq.join(SPARSE).display()))?;
    if dense.is_some() {
        std::fs::create_dir_all(seq.join(DENSE))?;
    }
    let filter = OcclusionFilter::default();
    for frame in 0..frames {
        let f = format!("{frame:010}");
        let (mut sparse, _) = project_rig_frame(&rig, &seq.join("velodyne"), &f, &ProjectOptions::default())?;
        filter.apply(&mut sparse);
        write_png16(&seq.join(SPARSE).join(format!("{f}.png")), &sparse)?;
        if let Some((gpu, focal, baseline, max_depth)) = dense {
            let l = load_rgb(&seq.join(IMAGES).join(format!("{f}.png")))?;
            let r = load_rgb(&seq.join(format!("image_03/data/{f}.png")))?;
            // 64 disparities reach down to f B / 64 metres; farther than max_depth is dropped.
            let disp = sgm(gpu, &grey(&l), &grey(&r), l.width, l.height, &SgmParams::default())?;
            let mut depth = disparity_to_depth(&disp, focal, baseline, 0.0);
            depth.data.iter_mut().filter(|v| **v as f64 > max_depth).for_each(|v| *v = 0.0);
            write_png16(&seq.join(DENSE).join(format!("{f}.png")), &depth)?;
        }
    }
    Ok(frames)
}
