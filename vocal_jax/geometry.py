"""The 6-DoF camera-state convention (docs/conventions.md §2) and the SE(3) helpers built on it,
up to the rigid flow of a depth map under a camera motion (the true flow the tests and
benchmarks compare Farneback with).

A pose is a 4×4 world-from-camera matrix ``T_w←c`` (KITTI: world = camera 0; camera frame x
right, y down, z forward). The label of the pair (i, i+1) is the relative motion
``T_rel = inv(T_i) · T_{i+1}`` in camera i's frame, written as six numbers in this order:

    x, y, z, roll, pitch, yaw        (metres, radians)

with ``R = Rz(yaw) · Ry(pitch) · Rx(roll)`` (scipy's extrinsic ``"xyz"`` Euler sequence).
Angles are returned in (−π, π], pitch in [−π/2, π/2].

Gimbal lock: at pitch = ±π/2 only ``roll ∓ yaw`` is defined. Where ``cos(pitch)`` is below
``_GIMBAL_EPS`` the extraction sets roll = 0 and puts the whole in-plane angle into yaw, so
``se3_from_6dof(relative_6dof(...))`` still reproduces the matrix exactly; away from the
singularity the angles themselves round-trip (their error grows like 1e-16 / cos(pitch)).

All functions take and return float64 numpy arrays and, except :func:`rigid_flow` (one
frame), accept any leading batch shape.
"""

from __future__ import annotations

import numpy as np

# Below this |cos(pitch)| the roll/yaw split is numerically meaningless (errors ~1e-16/cos).
_GIMBAL_EPS = 1e-9


def rotation_from_euler(angles: np.ndarray) -> np.ndarray:
    """Rotation matrices ``Rz(yaw) · Ry(pitch) · Rx(roll)``.

    Args:
      angles: (..., 3) rows ``roll, pitch, yaw`` in radians.

    Returns:
      (..., 3, 3) rotation matrices.
    """
    angles = np.asarray(angles, dtype=np.float64)
    roll, pitch, yaw = angles[..., 0], angles[..., 1], angles[..., 2]
    cr, sr = np.cos(roll), np.sin(roll)
    cp, sp = np.cos(pitch), np.sin(pitch)
    cy, sy = np.cos(yaw), np.sin(yaw)
    r = np.empty(angles.shape[:-1] + (3, 3), dtype=np.float64)
    r[..., 0, 0] = cy * cp
    r[..., 0, 1] = cy * sp * sr - sy * cr
    r[..., 0, 2] = cy * sp * cr + sy * sr
    r[..., 1, 0] = sy * cp
    r[..., 1, 1] = sy * sp * sr + cy * cr
    r[..., 1, 2] = sy * sp * cr - cy * sr
    r[..., 2, 0] = -sp
    r[..., 2, 1] = cp * sr
    r[..., 2, 2] = cp * cr
    return r


def euler_from_rotation(r: np.ndarray) -> np.ndarray:
    """Inverse of :func:`rotation_from_euler`.

    Args:
      r: (..., 3, 3) rotation matrices.

    Returns:
      (..., 3) rows ``roll, pitch, yaw``; at gimbal lock roll is 0 (see the module docstring).
    """
    r = np.asarray(r, dtype=np.float64)
    cos_pitch = np.hypot(r[..., 0, 0], r[..., 1, 0])
    pitch = np.arctan2(-r[..., 2, 0], cos_pitch)
    locked = cos_pitch < _GIMBAL_EPS
    roll = np.where(locked, 0.0, np.arctan2(r[..., 2, 1], r[..., 2, 2]))
    yaw = np.where(
        locked,
        np.arctan2(-r[..., 0, 1], r[..., 1, 1]),
        np.arctan2(r[..., 1, 0], r[..., 0, 0]),
    )
    return np.stack([roll, pitch, yaw], axis=-1)


def se3_from_6dof(v: np.ndarray) -> np.ndarray:
    """SE(3) matrices from six-number rows.

    Args:
      v: (..., 6) rows ``x, y, z, roll, pitch, yaw``.

    Returns:
      (..., 4, 4) homogeneous transforms.

    >>> import numpy as np
    >>> t = se3_from_6dof(np.array([0.0, 0.0, 1.0, 0.0, 0.1, 0.0]))
    >>> bool(np.allclose(relative_6dof(np.stack([np.eye(4), t]))[0], [0, 0, 1, 0, 0.1, 0]))
    True
    """
    v = np.asarray(v, dtype=np.float64)
    if v.shape[-1] != 6:
        raise ValueError(f"se3_from_6dof expects (..., 6) rows x, y, z, roll, pitch, yaw; got shape {v.shape}")
    t = np.zeros(v.shape[:-1] + (4, 4), dtype=np.float64)
    t[..., :3, :3] = rotation_from_euler(v[..., 3:])
    t[..., :3, 3] = v[..., :3]
    t[..., 3, 3] = 1.0
    return t


def sixdof_from_se3(t: np.ndarray) -> np.ndarray:
    """Six-number rows from SE(3) matrices (the inverse of :func:`se3_from_6dof`).

    Args:
      t: (..., 4, 4) transforms (only the top 3×4 is read).

    Returns:
      (..., 6) rows ``x, y, z, roll, pitch, yaw``.
    """
    t = np.asarray(t, dtype=np.float64)
    return np.concatenate([t[..., :3, 3], euler_from_rotation(t[..., :3, :3])], axis=-1)


def invert_se3(t: np.ndarray) -> np.ndarray:
    """Exact rigid inverse ``[Rᵀ, −Rᵀt]`` of (..., 4, 4) transforms."""
    t = np.asarray(t, dtype=np.float64)
    rt = np.swapaxes(t[..., :3, :3], -1, -2)
    out = np.zeros_like(t)
    out[..., :3, :3] = rt
    out[..., :3, 3] = -np.einsum("...ij,...j->...i", rt, t[..., :3, 3])
    out[..., 3, 3] = 1.0
    return out


def relative_motions(poses: np.ndarray) -> np.ndarray:
    """Relative motions ``inv(T_i) · T_{i+1}`` of consecutive poses.

    Args:
      poses: (n, 4, 4) world-from-camera poses.

    Returns:
      (n−1, 4, 4) motions, each in the earlier camera's frame.
    """
    poses = np.asarray(poses, dtype=np.float64)
    if poses.ndim != 3 or poses.shape[1:] != (4, 4):
        raise ValueError(f"poses must have shape (n, 4, 4); got {poses.shape}")
    return invert_se3(poses[:-1]) @ poses[1:]


def relative_6dof(poses: np.ndarray) -> np.ndarray:
    """The labels (docs/conventions.md §2): six numbers per consecutive pair.

    Args:
      poses: (n, 4, 4) world-from-camera poses.

    Returns:
      (n−1, 6) rows ``x, y, z, roll, pitch, yaw`` of ``inv(T_i) · T_{i+1}``.
    """
    return sixdof_from_se3(relative_motions(poses))


def chain(relative: np.ndarray) -> np.ndarray:
    """Compose relative motions into a trajectory that starts at the identity.

    Args:
      relative: (m, 4, 4) motions, motion k taking camera k to camera k+1.

    Returns:
      (m+1, 4, 4) world-from-camera poses, ``poses[0] = I``.
    """
    relative = np.asarray(relative, dtype=np.float64)
    if relative.ndim != 3 or relative.shape[1:] != (4, 4):
        raise ValueError(f"relative must have shape (m, 4, 4); got {relative.shape}")
    poses = np.empty((relative.shape[0] + 1, 4, 4), dtype=np.float64)
    poses[0] = np.eye(4)
    for k in range(relative.shape[0]):
        poses[k + 1] = poses[k] @ relative[k]
    return poses


MIRROR = np.diag([-1.0, 1.0, 1.0, 1.0])
"""The left–right mirror x → −x of the camera frame, as a 4×4 matrix (its own inverse)."""
MIRROR_SIGNS = np.array([-1.0, 1.0, 1.0, 1.0, -1.0, -1.0])
"""What the mirror does to the six numbers (docs/conventions.md §9)."""


def change_frame(transforms: np.ndarray, rotation: np.ndarray) -> np.ndarray:
    """Motions or poses of one camera expressed in another camera's axes on the same rig.

    Args:
      transforms: (..., 4, 4) motions (camera i+1 in camera i's frame) or poses relative to
        the first frame, in the axes of camera B.
      rotation: (3, 3) the rotation taking camera A's coordinates to camera B's
        (:meth:`vocal_jax.flow.Camera.rotation_to`), both at the same place.

    Returns:
      (..., 4, 4) the same motions in camera A's axes: Rᵀ · T · R with R the rotation as a
      4 × 4 transform. Chaining commutes with it, so motions and their poses stay consistent.

    B looks along the travel, A 0.02 rad below it, so in A's axes the travel points up (y is down):

    >>> r = rotation_from_euler(np.array([-0.02, 0.0, 0.0]))
    >>> forward = se3_from_6dof(np.array([0.0, 0.0, 1.0, 0.0, 0.0, 0.0]))
    >>> change_frame(forward, r)[:3, 3].round(4).tolist()
    [0.0, -0.02, 0.9998]
    """
    r = np.eye(4)
    r[:3, :3] = rotation
    return r.T @ np.asarray(transforms, np.float64) @ r


def mirror_6dof(v: np.ndarray) -> np.ndarray:
    """The motion of the left–right mirrored world: ``M · T · M`` with M = :data:`MIRROR`.

    With R = Rz(yaw)·Ry(pitch)·Rx(roll), M·Rz(c)·M = Rz(−c), M·Ry(b)·M = Ry(−b) and
    M·Rx(a)·M = Rx(a), and M·t = (−x, y, z): so x, pitch and yaw change sign, y, z and roll
    do not (``tests/test_geometry.py`` checks it against the matrices).

    Args:
      v: (..., 6) rows ``x, y, z, roll, pitch, yaw``.

    Returns:
      (..., 6) the mirrored rows.

    >>> mirror_6dof(np.array([0.1, 0.2, 1.0, 0.01, 0.02, 0.03])).tolist()
    [-0.1, 0.2, 1.0, 0.01, -0.02, -0.03]
    """
    return np.asarray(v, dtype=np.float64) * MIRROR_SIGNS


def rotation_angle(r: np.ndarray) -> np.ndarray:
    """Geodesic angle (radians) of (..., 3, 3) rotations, stable near 0 and π."""
    r = np.asarray(r, dtype=np.float64)
    # atan2 of |axis·sinθ| and cosθ keeps precision at small angles, where arccos loses it.
    skew = np.stack([r[..., 2, 1] - r[..., 1, 2], r[..., 0, 2] - r[..., 2, 0], r[..., 1, 0] - r[..., 0, 1]], -1)
    sin_t = 0.5 * np.linalg.norm(skew, axis=-1)
    cos_t = 0.5 * (np.trace(r, axis1=-2, axis2=-1) - 1.0)
    return np.arctan2(sin_t, cos_t)


def rigid_flow(depth: np.ndarray, motion: np.ndarray, intrinsics: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The flow of a static scene of known depth under a camera motion.

    Args:
      depth: (H, W) z-depth of each pixel of frame i, metres; inf for points at infinity (the
        sky), which move by the rotation alone.
      motion: (4, 4) relative motion ``inv(T_i) · T_{i+1}`` (camera i+1 in camera i's frame).
      intrinsics: (3, 3) camera matrix of both frames.

    Returns:
      ``(flow (H, W, 2), next_depth (H, W))``: each pixel's displacement from frame i to frame
      i+1 in pixels (dx, dy), and its z-depth in camera i+1 (inf where ``depth`` is).

    >>> k = np.array([[100.0, 0, 2], [0, 100.0, 2], [0, 0, 1]])
    >>> flow, _ = rigid_flow(np.full((5, 5), 10.0), se3_from_6dof(np.array([1.0, 0, 0, 0, 0, 0])), k)
    >>> flow[2, 2].tolist()  # one metre to the right at 10 m: the scene moves 10 px left
    [-10.0, 0.0]
    """
    depth = np.asarray(depth, dtype=np.float64)
    k = np.asarray(intrinsics, dtype=np.float64)
    h, w = depth.shape
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    ray = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(k).T
    to_next = invert_se3(np.asarray(motion, dtype=np.float64))
    finite = np.isfinite(depth)[..., None]
    x = np.where(finite, (ray * np.where(finite, depth[..., None], 1.0)) @ to_next[:3, :3].T + to_next[:3, 3], ray @ to_next[:3, :3].T)
    p = x @ k.T
    return p[..., :2] / p[..., 2:] - np.stack([u, v], -1), np.where(finite[..., 0], x[..., 2], np.inf)
