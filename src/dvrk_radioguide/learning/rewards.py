"""Rewards of the PPO training (ground truth is allowed here: training only).

The paper's composite reward per step, with our normalisations (``config/policy.yaml``, section
``reward``)::

    r = -lambda_d |P - T| / distance_scale           dense distance term
        + lambda_f F,  F = (CPS(t) - CPS(t-1)) / (s C1 / 2)   signal potential, per contact rate
        - lambda_q mean_j |qdot_j dt / action_max_j|  speed penalty
        + lambda_s [|P - T| < radius]                 success bonus (the episode ends there)
        - fault_penalty [tracking fault]

F is divided by the contact rate of the true source (s C1 / 2), so it does not depend on the
activity. ``distance`` keeps every term but F, ``signal`` every term but the distance one (F
then weighted by ``lambda_f_signal_only``), ``composite`` all of them.
"""
import torch

from ..config import Field

REWARD_NAMES = ("composite", "distance", "signal")

REWARD_SCHEMA = {
    "distance_scale_mm": Field(float, 100.0, "distance term: |P - T| in units of this (mm)", low=1e-3, high=1e4),
    "lambda_d": Field(float, 1.0, "weight of the distance term", low=0.0, high=1e4),
    "lambda_f": Field(float, 0.1, "weight of the signal potential F (the paper's 0.1)", low=0.0, high=1e4),
    "lambda_f_signal_only": Field(float, 1.0, "weight of F in the signal-only variant", low=0.0, high=1e4),
    "lambda_q": Field(float, 0.01, "weight of the speed penalty", low=0.0, high=1e4),
    "lambda_s": Field(float, 10.0, "success bonus", low=0.0, high=1e6),
    "fault_penalty": Field(float, 10.0, "penalty for a tracking fault", low=0.0, high=1e6),
    "success_radius_mm": Field(float, 5.0, "success: tip within this of the source (mm)", low=0.0, high=100.0),
}


class RewardError(ValueError):
    """An unknown reward variant or unusable input."""


class Reward:
    """``reward(distance_mm, cps, cps_prev, step_norm, fault, contact_cps)`` -> (r, success), batched."""

    def __init__(self, name, config):
        if name not in REWARD_NAMES:
            raise RewardError("reward %r is not one of %s" % (name, list(REWARD_NAMES)))
        self.name = name
        self.cfg = dict(config)
        c = self.cfg
        self.w_d = c["lambda_d"] if name in ("composite", "distance") else 0.0
        self.w_f = {"composite": c["lambda_f"], "distance": 0.0, "signal": c["lambda_f_signal_only"]}[name]

    def __call__(self, distance_mm, cps, cps_prev, step_norm, fault, contact_cps):
        """distance_mm (N,) after the step; cps, cps_prev (N,) readings after and before it;
        step_norm (N, 6) the joint change in units of the action bound; fault (N,) bool;
        contact_cps (N,) or scalar: s C1 / 2 of the true source."""
        c = self.cfg
        success = (distance_mm < c["success_radius_mm"]) & ~fault
        signal = (cps - cps_prev) / torch.as_tensor(contact_cps, dtype=cps.dtype, device=cps.device).clamp_min(1e-12)
        r = -self.w_d * distance_mm / c["distance_scale_mm"] + self.w_f * signal
        r = r - c["lambda_q"] * step_norm.abs().mean(-1)
        r = r + c["lambda_s"] * success.to(r.dtype) - c["fault_penalty"] * fault.to(r.dtype)
        return r, success
