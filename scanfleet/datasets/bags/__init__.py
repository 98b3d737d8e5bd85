"""Frames from ROS bags of real robots: Azure Kinect colour + registered depth, RealSense T265 odometry.

`BagFrameSource` reads ROS1 `.bag` files and ROS2 bag folders (sqlite3 or mcap) with rosbags'
AnyReader and yields `Frame`s in time order, merged across robots:

- colour (`rgb/image_raw`: bgra8, rgb8, bgr8, rgba8, mono8; or `rgb/image_raw/compressed`: jpeg, png)
  and registered depth (`depth_to_rgb/image_raw`: 16UC1 millimetres or 32FC1 metres) are paired by
  header stamp within `BagConfig.color_depth_tolerance_s`;
- intrinsics come from `rgb/camera_info` (ROS1 D, K, R, P or ROS2 d, k, r, p); with distortion
  (plumb_bob or rational_polynomial), colour (bilinear) and depth (nearest) are undistorted on ingest
  to the camera of P, without OpenCV;
- the camera pose is start (world <- odom) @ T265 pose (odom <- t265, slerped between odometry
  samples) @ T_t265_camera; frames without odometry within `pose_tolerance_s` are dropped and counted.

Modules: ``source`` (BagFrameSource, ReadReport, PoseTrack, group_frames), ``camera`` (CameraModel,
undistortion), ``decoding`` (image messages), ``containers`` (opening and salvaging bags) and
``start_transforms`` (ICP). Everything public is re-exported here.

ROS camera matrices put pixel centres at integer coordinates; scanfleet's Intrinsics (and COLMAP,
nerfstudio) put them at +0.5, so cx = K[0, 2] + 0.5.

Damaged input: a missing topic raises InputError naming the topic and the fix; per-message problems
(unknown encoding, size mismatch, undecodable data, no pose) are counted in `ReadReport.skipped`; a
truncated or corrupt bag (a recorder killed mid-write, an unindexed `.bag.active`, a ROS2 folder
without metadata.yaml) is read sequentially up to the fault, with a warning, and what was read is kept.
"""

from scanfleet.datasets.bags.camera import (
    DISTORTION_MODELS,
    CameraModel,
    Undistorter,
    camera_model_from_msg,
    distort_normalized,
    undistort_normalized,
)
from scanfleet.datasets.bags.decoding import COLOR_ENCODINGS, DEPTH_ENCODINGS, decode_color, decode_depth
from scanfleet.datasets.bags.source import BagFrameSource, PoseTrack, ReadReport, discover_namespaces, group_frames
from scanfleet.datasets.bags.start_transforms import (
    StartTransformError,
    StartTransformEstimate,
    check_start_estimates,
    estimate_start_transforms,
)

__all__ = [
    "COLOR_ENCODINGS", "DEPTH_ENCODINGS", "DISTORTION_MODELS", "BagFrameSource", "CameraModel", "PoseTrack",
    "ReadReport", "StartTransformError", "StartTransformEstimate", "check_start_estimates", "Undistorter", "camera_model_from_msg", "decode_color", "decode_depth",
    "discover_namespaces", "distort_normalized", "estimate_start_transforms", "group_frames", "undistort_normalized",
]
