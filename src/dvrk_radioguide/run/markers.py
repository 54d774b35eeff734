"""What the run shows in RViz, as plain data (no ROS): the ROS edge turns it into a MarkerArray.

``RunMarkers`` keeps the tip path and the Phase I heat map of a run and gives, each step, the
markers to show (``MarkerSpec``): the probe axis (arrow), the detection cone (atan(2r/l)), the
tip path, the heat map (each Phase I reading 15 mm out along the axis it was read on, blue to
red), the estimated source and, for the Bayesian modes, the posterior over the source (its most
probable particles as a point cloud, the more probable the more opaque). Positions in metres in
the arm's base frame.
"""
import collections
import math

import numpy as np

from .outcomes import finite_vector

ARROW, LINE_LIST, LINE_STRIP, SPHERE_LIST, SPHERE = "arrow", "line_list", "line_strip", "sphere_list", "sphere"

#: One marker: ``kind`` one of the shapes above, ``rgba`` and ``scale`` 4- and 3-tuples,
#: ``points`` a list of (x, y, z) (may be empty), ``colors`` one rgba per point or None,
#: ``position`` (x, y, z) of a single shape or None.
MarkerSpec = collections.namedtuple("MarkerSpec", "id ns kind rgba scale points colors position")

#: The markers whose points only grow during a run (an edge may convert just the new ones).
GROWING = ("tip_path", "phase1_heat_map")
#: The heat map's points lie this far out along the probe axis from the tip they were read at (m).
HEAT_OFFSET_M = 0.015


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


class RunMarkers:
    """The tip path and the Phase I heat map of one run, and the markers of each step."""

    def __init__(self, cone_half_angle_rad):
        self.cone_half_angle = float(cone_half_angle_rad)
        self.path = []          # (x, y, z) of the probe tip at every logged step
        self.heat_points = []   # (x, y, z) of each Phase I reading, out along its axis
        self.heat_values = []   # its raw CPS

    def add_step(self, tip, axis, cps_raw, scan):
        """One logged step: ``tip``, ``axis`` (3,) arrays; ``scan``: a Phase I step (heat map)."""
        self.path.append(tuple(tip.tolist()))
        if scan:
            self.heat_points.append(tuple((tip + HEAT_OFFSET_M * axis).tolist()))
            self.heat_values.append(cps_raw)

    def markers(self, tip, axis, source=None, posterior=None):
        """The markers to show now, for the probe at ``tip``/``axis`` and the estimate ``source``;
        ``posterior``: ``(points (k, 3) m, weights (k,))`` of the Bayesian modes, or None."""
        tip = np.asarray(tip, dtype=float)
        axis = np.asarray(axis, dtype=float)
        out = [MarkerSpec(0, "probe_axis", ARROW, (0.2, 0.6, 1.0, 1.0), (0.001, 0.002, 0.003),
                          [tuple(tip.tolist()), tuple((tip + 0.03 * axis).tolist())], None, None),
               MarkerSpec(1, "detection_cone", LINE_LIST, (1.0, 0.8, 0.2, 0.6), (0.0005, 0, 0),
                          [tuple(p.tolist()) for p in cone_segments(tip, axis, self.cone_half_angle, 0.04)],
                          None, None)]
        if self.path:
            out.append(MarkerSpec(2, "tip_path", LINE_STRIP, (0.9, 0.9, 0.9, 0.9), (0.0005, 0, 0), self.path,
                                  None, None))
        if self.heat_points:
            low, high = min(self.heat_values), max(self.heat_values)
            colours = [heat_colour(v, low, high) + (1.0,) for v in self.heat_values]
            out.append(MarkerSpec(3, "phase1_heat_map", SPHERE_LIST, (1, 1, 1, 1), (0.002,) * 3, self.heat_points,
                                  colours, None))
        if source is not None:
            out.append(MarkerSpec(4, "estimated_source", SPHERE, (1.0, 0.1, 0.1, 0.9), (0.004,) * 3, [], None,
                                  tuple(float(v) for v in source)))
        if posterior is not None:
            points, weights = posterior
            cloud = posterior_cloud(points, weights)
            if cloud is not None:
                out.append(MarkerSpec(5, "posterior", SPHERE_LIST, (1, 1, 1, 1), (0.0015,) * 3, cloud[0], cloud[1],
                                      None))
        return out


def posterior_cloud(points, weights):
    """The posterior's particles as (points, rgba colours) for a SPHERE_LIST: magenta, alpha from
    0.15 (the least probable shown) to 1 (the most probable), finite points only; None if none."""
    points = np.asarray(points, dtype=float).reshape(-1, 3)
    weights = np.asarray(weights, dtype=float).reshape(-1)
    ok = np.isfinite(points).all(-1) & np.isfinite(weights)
    if not ok.any():
        return None
    points, weights = points[ok], weights[ok]
    top = weights.max()
    alpha = 0.15 + 0.85 * (weights / top if top > 0 else np.ones_like(weights))
    return ([tuple(p.tolist()) for p in points], [(0.85, 0.2, 0.85, float(a)) for a in alpha])
