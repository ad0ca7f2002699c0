"""Small geometry helpers shared by the viewer and the VTK export (numpy only)."""
from __future__ import annotations

import numpy as np


def quat_z_to(normal) -> tuple:
    """Quaternion (w, x, y, z) of the shortest rotation turning +z onto the unit vector ``normal``."""
    n = np.asarray(normal, dtype=float)
    n = n / np.linalg.norm(n)
    c = float(n[2])
    if c < -0.999999:
        # Opposite vectors: any half turn about an axis perpendicular to z will do.
        return (0.0, 1.0, 0.0, 0.0)
    axis = np.cross([0.0, 0.0, 1.0], n)
    q = np.array([1.0 + c, *axis])
    q /= np.linalg.norm(q)
    return tuple(float(x) for x in q)


def rotation_matrix(q) -> np.ndarray:
    w, x, y, z = (float(v) for v in q)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


def plane_axes(normal) -> tuple:
    """The two in-plane unit axes of a wall (the images of x and y under quat_z_to):
    a wall's ``size = [a, b]`` spans a along the first and b along the second."""
    r = rotation_matrix(quat_z_to(normal))
    return r[:, 0], r[:, 1]


def wall_corners(point, normal, size) -> np.ndarray:
    """(4, 3) corners of a rectangular wall centred on ``point``, counter-clockwise about its normal."""
    u, v = plane_axes(normal)
    a, b = 0.5 * float(size[0]), 0.5 * float(size[1])
    p = np.asarray(point, dtype=float)
    return np.array([p - a * u - b * v, p + a * u - b * v, p + a * u + b * v, p - a * u + b * v])
