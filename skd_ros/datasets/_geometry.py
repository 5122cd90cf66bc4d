"""Rigid-pose helpers: quaternion <-> rotation, 4x4 <-> (translation, quaternion), pose messages.

Pure numpy. Quaternions are (x, y, z, w), the order of geometry_msgs/Quaternion. Every function
but ``rotation_zyx`` (one set of Euler angles) accepts a batch: leading dimensions are kept.
"""

import numpy as np
from numpy.typing import ArrayLike


def quat_to_matrix(q: ArrayLike) -> np.ndarray:
    """Return the rotation matrices (..., 3, 3) of quaternions (..., 4) in (x, y, z, w) order.

    The quaternion is normalised first; a zero quaternion is a ValueError.
    """
    q = np.asarray(q, dtype=np.float64)
    norm = np.linalg.norm(q, axis=-1, keepdims=True)
    if np.any(norm < 1e-12):
        raise ValueError('quat_to_matrix: zero-length quaternion')
    x, y, z, w = np.moveaxis(q / norm, -1, 0)
    rows = [
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ]
    return np.stack([np.stack(r, axis=-1) for r in rows], axis=-2)


def matrix_to_quat(rot: ArrayLike) -> np.ndarray:
    """Return unit quaternions (..., 4) in (x, y, z, w) order, w >= 0, of rotations (..., 3, 3).

    Shepperd's method: of the four algebraically equal formulas, use the one with the largest
    denominator, which keeps the result accurate for every rotation angle.
    """
    m = np.asarray(rot, dtype=np.float64)
    m00, m11, m22 = m[..., 0, 0], m[..., 1, 1], m[..., 2, 2]
    # Candidate k is 4 * q_k^2 for k = x, y, z, w.
    diag = np.stack(
        [1 + m00 - m11 - m22, 1 - m00 + m11 - m22, 1 - m00 - m11 + m22, 1 + m00 + m11 + m22],
        axis=-1,
    )
    # Row k: 4 * q_k * (x, y, z, w), computed from the off-diagonal terms.
    s_xy, s_xz, s_yz = (
        m[..., 0, 1] + m[..., 1, 0],
        m[..., 0, 2] + m[..., 2, 0],
        m[..., 1, 2] + m[..., 2, 1],
    )
    d_x, d_y, d_z = (
        m[..., 2, 1] - m[..., 1, 2],
        m[..., 0, 2] - m[..., 2, 0],
        m[..., 1, 0] - m[..., 0, 1],
    )
    cand = np.stack(
        [
            np.stack([diag[..., 0], s_xy, s_xz, d_x], axis=-1),
            np.stack([s_xy, diag[..., 1], s_yz, d_y], axis=-1),
            np.stack([s_xz, s_yz, diag[..., 2], d_z], axis=-1),
            np.stack([d_x, d_y, d_z, diag[..., 3]], axis=-1),
        ],
        axis=-2,
    )
    best = np.argmax(diag, axis=-1)
    q = np.take_along_axis(cand, best[..., None, None], axis=-2)[..., 0, :]
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    return np.where(q[..., 3:] < 0, -q, q)


def rotation_zyx(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """Return the 3x3 rotation Rz(yaw) @ Ry(pitch) @ Rx(roll) (angles in radians)."""
    cr, sr, cp, sp, cy, sy = (np.cos(roll), np.sin(roll), np.cos(pitch), np.sin(pitch),
                              np.cos(yaw), np.sin(yaw))  # fmt: skip
    rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    return rz @ ry @ rx


def pose_from_xyz_quat(t: ArrayLike, q: ArrayLike) -> np.ndarray:
    """Return 4x4 poses (..., 4, 4) from translations (..., 3) and quaternions (..., 4) (xyzw)."""
    t = np.asarray(t, dtype=np.float64)
    rot = quat_to_matrix(q)
    pose = np.zeros(rot.shape[:-2] + (4, 4))
    pose[..., :3, :3] = rot
    pose[..., :3, 3] = t
    pose[..., 3, 3] = 1.0
    return pose


def pose_to_xyz_quat(pose: ArrayLike) -> tuple[np.ndarray, np.ndarray]:
    """Split 4x4 poses (..., 4, 4) into translations (..., 3) and quaternions (..., 4) (xyzw)."""
    pose = np.asarray(pose, dtype=np.float64)
    return pose[..., :3, 3].copy(), matrix_to_quat(pose[..., :3, :3])


def invert_pose(pose: ArrayLike) -> np.ndarray:
    """Return the inverse of rigid 4x4 poses (..., 4, 4): [R^T, -R^T t]."""
    pose = np.asarray(pose, dtype=np.float64)
    rot_t = np.swapaxes(pose[..., :3, :3], -1, -2)
    inv = np.zeros_like(pose)
    inv[..., :3, :3] = rot_t
    inv[..., :3, 3] = -(rot_t @ pose[..., :3, 3:])[..., 0]
    inv[..., 3, 3] = 1.0
    return inv


def matrix_from_pose_msg(msg: object) -> np.ndarray:
    """Return the 4x4 pose of a geometry_msgs Pose (position, orientation) or Transform.

    Duck-typed, so it reads rosbags' and rclpy's message classes alike.
    """
    if hasattr(msg, 'position'):
        p, o = msg.position, msg.orientation
    elif hasattr(msg, 'translation'):
        p, o = msg.translation, msg.rotation
    else:
        raise TypeError(f'{type(msg).__name__} is neither a geometry_msgs Pose nor a Transform')
    return pose_from_xyz_quat([p.x, p.y, p.z], [o.x, o.y, o.z, o.w])
