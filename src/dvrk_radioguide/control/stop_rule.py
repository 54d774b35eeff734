"""When to say "localised", from observations only (no ground truth).

An arm is declared localised when all of these hold:
- the angle module's fit is good (``ok``: enough samples, finite, reduced chi^2 in bounds);
- its estimated source lies within ``max_distance_mm`` of the probe tip;
- its position uncertainty (sqrt of the covariance trace) is at most ``max_sigma_mm``;
- the probe points at it: the angle between the axis and the direction tip -> estimate is at
  most ``max_angle_deg`` (a close, weak source off to the side and a stronger one farther away
  can explain the same readings; pointing at it removes most of that ambiguity);
- the reading level agrees with that estimate: ``cps_level`` is at least ``level_fraction``
  times the rate the model predicts at the estimated distance, detection angle and activity, and
  at least ``min_cps`` (a source that close is not faint). ``cps_level`` is the caller's measure of the
  rate at the current tip: the scan mode passes the round's blurred grid peak (tip held, probe
  pointed at the peak), a policy mode the Kalman-filtered reading.
"""
import math

import torch

from ..config import Field
from ..probe.probe_model import expected_cps_dist_angle

STOP_RULE_SCHEMA = {
    "max_distance_mm": Field(float, 3.0, "estimated source at most this far from the tip (mm)", low=0.0, high=100.0),
    "max_sigma_mm": Field(float, 1.5, "estimate's uncertainty sqrt(trace cov) at most this (mm)", low=0.0, high=100.0),
    "max_angle_deg": Field(float, 30.0, "estimate at most this far off the probe axis (deg)", low=0.0, high=180.0),
    "level_fraction": Field(float, 0.5, "reading level at least this fraction of the model's rate at the estimate",
                            low=0.0, high=1.0),
    "min_cps": Field(float, 2.0, "reading level at least this (cps)", low=0.0, high=1e6),
}


class StopRule:
    """``decide(estimate, cps_level) -> (N,) bool`` with the thresholds of section ``stop_rule``."""

    def __init__(self, probe_params, config):
        self.params = probe_params
        self.cfg = dict(config)

    def predicted_level(self, estimate):
        """Model rate (N,) at the estimate's distance and angle (from the pose the caller's
        ``cps_level`` was read at) with the estimated activity."""
        unit = self.params.replace(activity_scale=1.0, background_scale=0.0)
        dist = torch.nan_to_num(estimate.distance_mm, nan=1e9, posinf=1e9)
        angle = torch.nan_to_num(estimate.angle_rad, nan=math.pi)
        a = expected_cps_dist_angle(dist, angle, unit, validate=False)
        return estimate.activity * a + self.params.background_cps

    def decide(self, estimate, cps_level):
        cfg = self.cfg
        level = torch.as_tensor(cps_level, dtype=estimate.distance_mm.dtype, device=estimate.distance_mm.device)
        level = torch.nan_to_num(level, nan=-1.0)
        close = estimate.distance_mm <= cfg["max_distance_mm"]
        sure = estimate.sigma_mm <= cfg["max_sigma_mm"]
        ahead = estimate.angle_rad <= math.radians(cfg["max_angle_deg"])
        bright = (level >= cfg["level_fraction"] * self.predicted_level(estimate)) & (level >= cfg["min_cps"])
        return estimate.ok & close & sure & ahead & bright
