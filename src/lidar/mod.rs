//! LiDAR scans to sparse depth maps: KITTI Velodyne files, the projection reference (monodepth2's
//! `generate_depth_map`), several LiDARs merged into one camera, and an occlusion filter.

pub mod occlusion;
pub mod project;
pub mod velodyne;
