"""Template viewpoints (paper Sec. 3.3): a Fibonacci sphere times in-plane rotations.

The number of directions for an angular spacing alpha is ``floor(4 pi / alpha^2)`` (alpha in
radians): each direction owns a spherical cap of area ~alpha^2 on the unit sphere (area 4 pi).
The spherical Fibonacci lattice of Marques et al. (2013) places any number of points, even or
odd, so the count is used as is. Each direction gets ``360 / delta`` in-plane rotations, so

    N_V = floor(4 pi / alpha^2) * (360 / delta)

which gives the paper's counts: (25, 60) -> 66 * 6 = 396, (15, 45) -> 183 * 8 = 1464,
(20, 60) -> 103 * 6 = 618, (30, 60) -> 45 * 6 = 270, (30, 45) -> 45 * 8 = 360,
(45, 60) -> 20 * 6 = 120 (``tests/test_views.py`` checks all six).
"""
from __future__ import annotations

import math

import numpy as np

from geo6dpose.errors import ConfigError
from geo6dpose.geometry import look_at_rotation


def _is_number(x) -> bool:
    """A real number (Python or numpy), not a bool or a string."""
    return isinstance(x, (int, float, np.integer, np.floating)) and not isinstance(x, (bool, np.bool_))


def num_directions(alpha_deg: float) -> int:
    """Directions on the sphere for angular spacing ``alpha_deg``: floor(4 pi / alpha^2), at least 1.

    Raises ConfigError unless alpha is a number of degrees in (0, 180] whose count is finite.
    """
    # ``not 0 < a <= 180`` is also true for NaN (every comparison with NaN is false)
    if not (_is_number(alpha_deg) and 0 < alpha_deg <= 180):
        raise ConfigError(f"alpha_deg must be a number of degrees in (0, 180], got {alpha_deg!r}")
    cap = math.radians(alpha_deg) ** 2  # underflows to 0 for alpha below ~1e-160 deg
    if cap == 0.0 or not math.isfinite(4 * math.pi / cap):
        raise ConfigError(f"alpha_deg {alpha_deg!r} is too small: 4 pi / alpha^2 directions overflow")
    return max(1, math.floor(4 * math.pi / cap))


def num_inplane(delta_deg: float) -> int:
    """In-plane rotations for a step of ``delta_deg``: 360 / delta, at least 1.

    Raises ConfigError unless delta is a finite step in (0, 360] that divides 360 (to 1e-9). The
    range check comes first: NaN fails every comparison and a huge step (3.6e11) gives
    360 / delta ~ 1e-9, which the divisibility test alone would round to 0 rotations.
    """
    if not (_is_number(delta_deg) and 0 < delta_deg <= 360):
        raise ConfigError(f"delta_deg must be a number of degrees in (0, 360], got {delta_deg!r}")
    n = 360.0 / delta_deg
    k = round(n)
    if k < 1 or abs(n - k) > 1e-9:
        raise ConfigError(f"delta_deg must divide 360, got {delta_deg!r}")
    return int(k)


def fibonacci_sphere(n: int) -> np.ndarray:
    """``n`` near-uniform unit vectors ``(nx3)``: the spherical Fibonacci lattice.

    Point i sits at height z_i = 1 - (2 i + 1) / n and azimuth 2 pi i / phi (phi the golden ratio),
    so every point owns an equal-area band slice.
    """
    i = np.arange(n, dtype=np.float64)
    z = 1.0 - (2.0 * i + 1.0) / n
    r = np.sqrt(np.clip(1.0 - z * z, 0.0, None))
    golden = (1.0 + math.sqrt(5.0)) / 2.0
    phi = 2.0 * math.pi * i / golden
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)


def view_rotations(alpha_deg: float, delta_deg: float) -> np.ndarray:
    """Rotations ``R_cam_from_obj (N_V x 3 x 3)`` of all template views.

    Direction-major order: views ``[k * n_inplane, (k + 1) * n_inplane)`` share sphere point k.
    The camera sits on the sphere at direction v (object frame), looking at the origin; the
    in-plane rotation turns the camera about its optical axis by multiples of delta.
    """
    dirs = fibonacci_sphere(num_directions(alpha_deg))
    n_in = num_inplane(delta_deg)
    out = np.empty((len(dirs) * n_in, 3, 3))
    for k, v in enumerate(dirs):
        R_look = look_at_rotation(-v)  # optical axis from the camera position v towards the origin
        for j in range(n_in):
            a = math.radians(j * delta_deg)
            c, s = math.cos(a), math.sin(a)
            R_roll = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
            out[k * n_in + j] = R_roll @ R_look
    return out


def num_views(alpha_deg: float, delta_deg: float) -> int:
    """N_V for (alpha, delta), without building the rotations."""
    return num_directions(alpha_deg) * num_inplane(delta_deg)
