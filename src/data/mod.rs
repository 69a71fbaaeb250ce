//! Data on disk: calibration files (more to come: datasets, samplers).

pub mod calib;
