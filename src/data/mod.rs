//! Data on disk: calibration files, training datasets and their augmentation.

pub mod augment;
pub mod calib;
pub mod dataset;
pub mod prepare;
