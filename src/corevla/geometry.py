"""Small rigid-body helpers (wxyz quaternions, 4x4 poses)."""

from __future__ import annotations

import numpy as np


def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """Rotation matrix of a wxyz quaternion."""
    w, x, y, z = np.asarray(q, dtype=np.float64) / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def pose_matrix(position: np.ndarray, quaternion: np.ndarray) -> np.ndarray:
    m = np.eye(4)
    m[:3, :3] = quat_to_matrix(quaternion)
    m[:3, 3] = position
    return m


def quat_angle(q1: np.ndarray, q2: np.ndarray) -> float:
    """Rotation angle (radians) between two wxyz quaternions."""
    d = abs(float(np.dot(q1 / np.linalg.norm(q1), q2 / np.linalg.norm(q2))))
    return 2.0 * float(np.arccos(min(1.0, d)))


def box_surface_distance(point: np.ndarray, position: np.ndarray, quaternion: np.ndarray, half_extents) -> float:
    """Signed distance from ``point`` to the surface of an oriented box (negative inside)."""
    R = quat_to_matrix(quaternion)
    local = R.T @ (np.asarray(point, dtype=np.float64) - np.asarray(position, dtype=np.float64))
    q = np.abs(local) - np.asarray(half_extents, dtype=np.float64)
    outside = np.linalg.norm(np.maximum(q, 0.0))
    inside = min(float(np.max(q)), 0.0)
    return float(outside + inside)
