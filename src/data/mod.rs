//! Data on disk: training datasets and their augmentation (calibration files: `io::calib`).

pub mod augment;
pub mod dataset;
pub mod prepare;
