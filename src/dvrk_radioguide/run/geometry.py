"""Probe geometry of a run (numpy, no ROS): where an estimate lies seen from the probe, and the
retract pose along the probe axis."""
import math

import numpy as np

from .outcomes import LocalizeError, finite_vector


def estimate_geometry(tip, axis, source):
    """(angle off the axis in degrees, distance in mm) of ``source`` seen from the probe tip."""
    tip, axis, source = finite_vector(tip, 3, "tip"), finite_vector(axis, 3, "axis"), finite_vector(source, 3, "source")
    offset = source - tip
    distance = float(np.linalg.norm(offset))
    norm = float(np.linalg.norm(axis))
    if distance < 1e-12 or norm < 1e-12:
        return 0.0, 1e3 * distance
    cos = float(np.clip(offset.dot(axis) / (distance * norm), -1.0, 1.0))
    return math.degrees(math.acos(cos)), 1e3 * distance


def retract_pose(probe_pose, distance_m):
    """The probe pose (4, 4) moved ``distance_m`` back along its own axis (-z), same orientation."""
    pose = np.array(probe_pose, dtype=float)
    if pose.shape != (4, 4) or not np.all(np.isfinite(pose)):
        raise LocalizeError("probe_pose must be a finite 4x4 matrix")
    if not (math.isfinite(distance_m) and distance_m >= 0):
        raise LocalizeError("retract distance must be >= 0 m, got %r" % (distance_m,))
    out = pose.copy()
    out[:3, 3] = pose[:3, 3] - distance_m * pose[:3, 2]
    return out
