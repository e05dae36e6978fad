"""Pure, batched, differentiable geometry, losses and blocks for 6D pose estimation.

Conventions, stated once in ``docs/conventions.md`` and used by every op here:

* lengths in metres, angles in radians, column vectors: ``x_cam = R_m2c @ x_model + t_m2c``;
* rotations are model -> camera (``R_m2c``, ``(N, 3, 3)``), translations ``t_m2c`` ``(N, 3)``;
* quaternions are ``(w, x, y, z)``, scalar first (Kornia's order), unit norm; the 6D rotation code is
  the first two **columns** ``(r11, r21, r31, r12, r22, r32)``;
* intrinsics ``K = [[fx, s, cx], [0, fy, cy], [0, 0, 1]]`` in pixels, OpenCV pixel centres (the
  centre of pixel ``(i, j)`` is at ``(u, v) = (i, j)``); the camera looks down ``+z``, ``x`` right,
  ``y`` down;
* boxes ``(N, 4)`` are ``(x1, y1, x2, y2)`` in ``K``'s pixel frame; ``K`` is one ``(3, 3)`` shared by
  all RoIs or ``(N, 3, 3)``;
* the virtual RoI camera ``(K_roi, R_roi)``, the homography ``H = K_roi R_roi^T K^-1`` and the pose
  codes are exactly those of ``docs/conventions.md``.

The ops keep the input dtype and device, never cast silently, and raise ``ValueError`` /
``TypeError`` naming the argument on bad input; the ones on the model's hot path take
``validate=False`` to skip their checks.
"""

from torchvision_pose.ops.losses import (
    corner_reprojection_loss,
    point_matching_loss,
    symmetric_point_matching_loss,
)
from torchvision_pose.ops.non_local import NonLocalBlock2d
from torchvision_pose.ops.pose_coder import (
    DEPTH_PRIORS,
    PARAMETERIZATIONS,
    PoseCoder,
    decode_pose,
    decode_pose_direct,
    encode_pose,
    encode_pose_direct,
)
from torchvision_pose.ops.roi_camera import roi_homography, roi_intrinsics, roi_rotation
from torchvision_pose.ops.roi_pooling import AllLevelsRoIAlign
from torchvision_pose.ops.rotations import (
    matrix_to_quaternion,
    matrix_to_rotation_6d,
    quaternion_to_matrix,
    rotation_6d_to_matrix,
    rotation_angle,
)

__all__ = [
    "roi_intrinsics",
    "roi_rotation",
    "roi_homography",
    "quaternion_to_matrix",
    "matrix_to_quaternion",
    "rotation_6d_to_matrix",
    "matrix_to_rotation_6d",
    "rotation_angle",
    "PoseCoder",
    "encode_pose",
    "decode_pose",
    "encode_pose_direct",
    "decode_pose_direct",
    "PARAMETERIZATIONS",
    "DEPTH_PRIORS",
    "point_matching_loss",
    "symmetric_point_matching_loss",
    "corner_reprojection_loss",
    "NonLocalBlock2d",
    "AllLevelsRoIAlign",
]
