"""Point clouds for FP3: depth + intrinsics + extrinsics to (N, 6) base-frame clouds with colour.

``clouds_from_observation(obs)`` is what the live runner calls; ``cloud_from_depth`` is the per-view core the
converter uses; ``PointDropout`` is the training-only augmentation. See docs/data.md.
"""

from fp3.perception.cloud import (
    ParallelPerception,
    PerceptionConfig,
    PointDropout,
    StatisticalOutlierConfig,
    ViewCloud,
    backproject,
    cloud_from_depth,
    cloud_from_frame,
    clouds_from_frames,
    clouds_from_observation,
    crop_mask,
    default_fps_height,
    farthest_point_indices,
    fuse,
    pad_by_repeat,
    statistical_inliers,
    transform_points,
    valid_depth_mask,
    voxel_representatives,
)

__all__ = [
    "ParallelPerception",
    "PerceptionConfig",
    "PointDropout",
    "StatisticalOutlierConfig",
    "ViewCloud",
    "backproject",
    "cloud_from_depth",
    "cloud_from_frame",
    "clouds_from_frames",
    "clouds_from_observation",
    "crop_mask",
    "default_fps_height",
    "farthest_point_indices",
    "fuse",
    "pad_by_repeat",
    "statistical_inliers",
    "transform_points",
    "valid_depth_mask",
    "voxel_representatives",
]
