"""Marker geometry of the run's RViz display (numpy, no ROS): the probe's detection cone and the
heat-map colours."""
import math

import numpy as np

from .outcomes import finite_vector


def cone_half_angle(probe_params):
    """Half-angle (rad) of the probe's detection cone atan(2r / l), inside which f(alpha) = 1."""
    return math.atan(2.0 * probe_params.r_mm / probe_params.l_mm)


def cone_segments(tip, axis, half_angle, length, n=12):
    """Line segments (2n, 3) of a cone: n rays from the tip and n rim chords (pairs of points)."""
    tip, axis = finite_vector(tip, 3, "tip"), finite_vector(axis, 3, "axis")
    axis = axis / np.linalg.norm(axis)
    helper = np.array([1.0, 0.0, 0.0]) if abs(axis[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    u = np.cross(axis, helper)
    u /= np.linalg.norm(u)
    v = np.cross(axis, u)
    radius = length * math.tan(half_angle)
    phis = np.linspace(0.0, 2 * math.pi, n, endpoint=False)
    rim = tip + length * axis + radius * (np.cos(phis)[:, None] * u + np.sin(phis)[:, None] * v)
    segments = []
    for k in range(n):
        segments += [tip, rim[k], rim[k], rim[(k + 1) % n]]
    return np.array(segments)


def heat_colour(value, low, high):
    """(r, g, b) in [0, 1] for ``value`` on [low, high]: blue (low) - green - yellow - red (high)."""
    if not (math.isfinite(value) and math.isfinite(low) and math.isfinite(high)) or high <= low:
        return (0.5, 0.5, 0.5)
    x = min(max((value - low) / (high - low), 0.0), 1.0)
    stops = [(0.0, (0.1, 0.2, 0.9)), (0.35, (0.1, 0.8, 0.3)), (0.7, (0.95, 0.9, 0.1)), (1.0, (0.9, 0.1, 0.1))]
    for (x0, c0), (x1, c1) in zip(stops, stops[1:]):
        if x <= x1:
            w = (x - x0) / (x1 - x0)
            return tuple(float(a + w * (b - a)) for a, b in zip(c0, c1))
    return stops[-1][1]
