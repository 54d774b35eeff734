"""The simulated gamma probe: a reading from the probe model for a given arm pose.

The probe tip and axis come from the jaw-tip pose the arm reports (``measured_cp``) and the
fixed probe-in-jaw transform of ``config/kinematics.yaml``; the rate from the Corrected Solid
Angle Model; the noise from ``counting_noise``. No ROS here: ``ros/probe_sim_node.py`` feeds it.
"""
import numpy as np

from .counting_noise import NoiseModel
from .probe_model import ProbeParams, expected_cps


class SimulatedProbe:
    """``read(jaw_pose, target) -> (cps, counts, expected)`` with seeded counting noise."""

    def __init__(self, probe_transform, params=None, noise=None, seed=0):
        probe_transform = np.asarray(probe_transform, dtype=float)
        if probe_transform.shape != (4, 4) or not np.all(np.isfinite(probe_transform)):
            raise ValueError("probe_transform must be a finite 4x4 matrix")
        self.probe_transform = probe_transform
        self.params = params if params is not None else ProbeParams.from_config()
        self.noise = noise if noise is not None else NoiseModel.from_config()
        self.rng = np.random.default_rng(seed)

    def tip_axis(self, jaw_pose):
        """Probe tip (3,) and unit axis (3,) from a jaw-tip pose (4,4) in the same frame."""
        pose = np.asarray(jaw_pose, dtype=float) @ self.probe_transform
        return pose[:3, 3], pose[:3, 2]

    def read(self, jaw_pose, target):
        target = np.asarray(target, dtype=float)
        if target.shape != (3,) or not np.all(np.isfinite(target)):
            raise ValueError("target must be 3 finite numbers (x, y, z in metres), got %r" % (target,))
        tip, axis = self.tip_axis(jaw_pose)
        rate = float(expected_cps(tip, axis, target, self.params))
        cps, counts = self.noise.sample(rate, self.rng)
        return float(cps), int(round(counts)), rate
