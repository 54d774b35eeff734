"""The Phase II policy's observation vector, built on the robot side.

Observation (``PolicyObservation``, one row per arm, float32): everything is built from what
the robot observes (``Observation``) and the angle module's estimate (``AngleEstimate``); no
ground truth. Readings are turned into the *signal fraction* (cps - background) / (s_est C1 / 2),
the share of the contact rate of a source of the estimated activity, so the policy does not
depend on the source's absolute activity. Blocks, in order (sizes for k = history steps):

- joint positions, scaled to [-1, 1] over the joint limits (6);
- the last joint change qd dt, in units of the per-joint action bound (6);
- the signal fraction of the raw reading of the last k steps, as log10 mapped to about [0, 1] (k),
  and of the current Kalman-filtered reading (1);
- the probe tip of the k - 1 previous steps relative to the current tip, per 10 mm (3 (k - 1));
- the estimate: source minus tip in the base frame and in the probe frame, per 100 mm (3 + 3),
  its distance per 100 mm (1), its angle off the probe axis per 90 deg (1), log10 of its
  uncertainty sigma_mm / 3 (1), the fit-quality flag and whether there is an estimate (2), log
  of the estimated over the believed activity (1);
- three joint steps by damped least squares on the probe Jacobian, in units of the action
  bound: the tip towards a point ``goal_standoff_mm`` short of the estimate along the axis (error
  clipped to ``goal_clip_mm``, orientation held),
  the axis turned onto the estimate (clipped to ``goal_clip_deg``, tip held), and the tip
  forward along its axis by ``goal_clip_mm`` (6 + 6 + 6).

Action: joint increments ``max_step * tanh(u)`` (per joint, ``action_max``), u from the Gaussian
policy (the mean at evaluation and on the robot), added to the measured joints and clamped to
the joint limits.
"""
import math

import torch

from ..config import Field
from ..robot import psm_model

#: Bumped whenever the observation layout or the action changes (a policy file records it).
CODE_VERSION = 2

OBSERVATION_SCHEMA = {
    "history_steps": Field(int, 4, "k: steps of reading and tip history in the observation", low=1, high=32),
    "action_max": Field(list, [0.03, 0.03, 0.004, 0.1, 0.1, 0.1],
                        "largest joint change per 0.1 s step (rad, rad, m, rad, rad, rad)", length=6, low=1e-6),
    "joint_margin": Field(list, [0.02, 0.02, 0.002, 0.02, 0.02, 0.02],
                          "setpoints stay this far inside the joint limits", length=6, low=0.0),
    "goal_clip_mm": Field(float, 20.0, "tip error of the joint-step feature clipped to this (mm)", low=0.1, high=500.0),
    "goal_standoff_mm": Field(float, 2.0, "the tip's goal: this far short of the estimate along the probe axis (mm)",
                              low=0.0, high=50.0),
    "goal_clip_deg": Field(float, 30.0, "rotation of the joint-step feature clipped to this (deg)", low=0.1, high=180.0),
    "damping": Field(float, 1e-3, "damping of the least-squares joint step", low=0.0, high=1.0),
}

SIGNAL_FLOOR = 1e-4  # signal fractions below this read as this (log10 -> -4)


def observation_size(history_steps):
    k = int(history_steps)
    return 6 + 6 + k + 1 + 3 * (k - 1) + 3 + 3 + 1 + 1 + 1 + 2 + 1 + 18


def signal_feature(cps, params, activity):
    """log10 of the signal fraction (cps - b C2) / (s C1 / 2), mapped so 1e-4 -> 0 and 1 -> 1."""
    contact = (activity * params.c1 * 0.5).clamp_min(1e-12)
    frac = ((cps - params.background_cps) / contact).clamp(SIGNAL_FLOOR, 10.0)
    return torch.log10(frac) / 4.0 + 1.0


class PolicyObservation:
    """Builds the policy's observation for N arms, keeping the last k readings and tips.

    ``update(obs)`` takes in one control cycle's observation (every cycle, Phase I included, so
    the history is full when Phase II starts); ``build(obs, estimate, has_estimate)`` returns the
    (N, size) float32 observation. ``reset(obs, mask)`` fills an arm's history with its first
    observation.
    """

    def __init__(self, n, kinematics, probe_params, config):
        self.n = int(n)
        self.kin = kinematics
        self.params = probe_params
        self.cfg = dict(config)
        self.k = int(self.cfg["history_steps"])
        self.size = observation_size(self.k)
        dt, dev = kinematics.dtype, kinematics.device
        self.dtype, self.device = dt, dev
        self.action_max = torch.tensor(self.cfg["action_max"], dtype=dt, device=dev)
        lower = torch.tensor(psm_model.JOINT_LOWER, dtype=dt, device=dev)
        upper = torch.tensor(psm_model.JOINT_UPPER, dtype=dt, device=dev)
        margin = torch.tensor(self.cfg["joint_margin"], dtype=dt, device=dev)
        self.q_mid, self.q_half = 0.5 * (upper + lower), 0.5 * (upper - lower)
        self.q_low, self.q_high = lower + margin, upper - margin
        self.cps = torch.zeros(self.n, self.k, dtype=dt, device=dev)   # raw readings, newest first
        self.tips = torch.zeros(self.n, self.k, 3, dtype=dt, device=dev)
        self.eye = torch.eye(6, dtype=dt, device=dev) * self.cfg["damping"] ** 2
        self.believed = max(probe_params.activity_scale, 1e-12)

    def reset(self, obs, mask=None):
        mask = torch.ones(self.n, dtype=torch.bool, device=self.device) if mask is None else mask
        cps = torch.as_tensor(obs.cps_raw, dtype=self.dtype, device=self.device)
        tip = torch.as_tensor(obs.tip, dtype=self.dtype, device=self.device)
        self.cps = torch.where(mask[:, None], cps[:, None].expand(self.n, self.k), self.cps)
        self.tips = torch.where(mask[:, None, None], tip[:, None].expand(self.n, self.k, 3), self.tips)

    def update(self, obs):
        cps = torch.as_tensor(obs.cps_raw, dtype=self.dtype, device=self.device)
        tip = torch.as_tensor(obs.tip, dtype=self.dtype, device=self.device)
        self.cps = torch.cat([cps[:, None], self.cps[:, :-1]], 1)
        self.tips = torch.cat([tip[:, None], self.tips[:, :-1]], 1)

    def joint_steps(self, q, tip, axis, source, jac=None):
        """Three damped least-squares joint steps (N, 18), in units of action_max: the tip towards
        the estimate less the standoff (orientation held), the axis turned onto it (tip held), and the tip forward
        along the axis by goal_clip_mm (orientation held)."""
        err = source - tip
        dist = err.norm(dim=-1, keepdim=True)
        clip = 1e-3 * self.cfg["goal_clip_mm"]
        # the goal sits goal_standoff_mm short of the estimate along the axis, so the tip stops
        # with the source ahead of its face (a source behind the face reads as background)
        goal = err - 1e-3 * self.cfg["goal_standoff_mm"] * axis
        err_p = goal * (clip / goal.norm(dim=-1, keepdim=True).clamp_min(1e-12)).clamp_max(1.0)
        unit = err / dist.clamp_min(1e-12)
        cross = torch.cross(axis, unit, dim=-1)
        sin_a = cross.norm(dim=-1, keepdim=True)
        angle = torch.atan2(sin_a, (axis * unit).sum(-1, keepdim=True)).clamp_max(math.radians(self.cfg["goal_clip_deg"]))
        err_r = cross / sin_a.clamp_min(1e-12) * angle
        err_r = torch.where(dist > 1e-6, err_r, torch.zeros_like(err_r))
        zero = torch.zeros_like(err_p)
        rhs = torch.stack([torch.cat([err_p, zero], -1), torch.cat([zero, err_r], -1),
                           torch.cat([axis * clip, zero], -1)], -1)  # (N, 6, 3)
        jac = (self.kin.jacobian_probe(q) if jac is None else jac) * self.action_max  # columns per action bound
        jjt = torch.matmul(jac, jac.transpose(1, 2)) + self.eye
        dq = torch.matmul(jac.transpose(1, 2), torch.linalg.solve(jjt, rhs))  # (N, 6, 3)
        return dq.transpose(1, 2).reshape(self.n, 18).clamp(-3.0, 3.0)

    def settle_step(self, q, tip, axis, source, pos_clip_mm=3.0, rot_clip_deg=6.0):
        """One joint step (N, 6) in units of action_max towards the standoff point with the axis
        turning onto the estimate: tip error clipped to ``pos_clip_mm``, rotation to
        ``rot_clip_deg``, solved together, then scaled as a whole (not per joint, which would
        bend its direction) so that no joint exceeds its bound."""
        err = source - tip
        dist = err.norm(dim=-1, keepdim=True)
        goal = err - 1e-3 * self.cfg["goal_standoff_mm"] * axis
        err_p = goal * (1e-3 * pos_clip_mm / goal.norm(dim=-1, keepdim=True).clamp_min(1e-12)).clamp_max(1.0)
        unit = err / dist.clamp_min(1e-12)
        cross = torch.cross(axis, unit, dim=-1)
        sin_a = cross.norm(dim=-1, keepdim=True)
        angle = torch.atan2(sin_a, (axis * unit).sum(-1, keepdim=True)).clamp_max(math.radians(rot_clip_deg))
        err_r = torch.where(dist > 1e-6, cross / sin_a.clamp_min(1e-12) * angle, torch.zeros_like(cross))
        jac = self.kin.jacobian_probe(q) * self.action_max
        jjt = torch.matmul(jac, jac.transpose(1, 2)) + self.eye
        e = torch.cat([err_p, err_r], -1).unsqueeze(-1)
        dq = torch.matmul(jac.transpose(1, 2), torch.linalg.solve(jjt, e)).squeeze(-1)
        return dq / dq.abs().max(dim=-1, keepdim=True).values.clamp_min(1.0)

    def build(self, obs, estimate, has_estimate):
        dt, dev = self.dtype, self.device
        q = torch.as_tensor(obs.q, dtype=dt, device=dev)
        qd = torch.as_tensor(obs.qd, dtype=dt, device=dev)
        tip = torch.as_tensor(obs.tip, dtype=dt, device=dev)
        axis = torch.as_tensor(obs.axis, dtype=dt, device=dev)
        filt = torch.as_tensor(obs.cps_filtered, dtype=dt, device=dev)
        act = estimate.activity.to(dt).clamp_min(1e-12)
        source = estimate.source.to(dt)
        step = (qd * 0.1 / self.action_max).clamp(-3.0, 3.0)
        sig = signal_feature(self.cps, self.params, act[:, None])
        sig_f = signal_feature(filt, self.params, act)[:, None]
        dtips = ((self.tips[:, 1:] - tip[:, None]) / 0.01).clamp(-5.0, 5.0).reshape(self.n, -1)
        rel = source - tip
        # one pass of the chain gives the probe pose and its Jacobian (q comes from an Observation,
        # whose forward kinematics already checked it)
        pose, jac = self.kin._probe_pose_jacobian(q)
        rel_probe = torch.matmul(pose[:, :3, :3].transpose(1, 2), rel.unsqueeze(-1)).squeeze(-1)
        dist = rel.norm(dim=-1, keepdim=True)
        cosang = (rel * axis).sum(-1, keepdim=True) / dist.clamp_min(1e-12)
        angle = torch.acos(cosang.clamp(-1.0, 1.0))
        sigma = torch.nan_to_num(estimate.sigma_mm.to(dt), nan=1e3, posinf=1e3).clamp(0.1, 1e3)
        parts = [
            (q - self.q_mid) / self.q_half, step, sig, sig_f, dtips,
            (rel / 0.1).clamp(-3.0, 3.0), (rel_probe / 0.1).clamp(-3.0, 3.0), (dist / 0.1).clamp_max(3.0),
            angle / (0.5 * math.pi), (torch.log10(sigma) / 3.0)[:, None],
            estimate.ok.to(dt)[:, None], has_estimate.to(dt)[:, None],
            torch.log(act / self.believed).clamp(-3.0, 3.0)[:, None],
            self.joint_steps(q, tip, axis, source, jac),
        ]
        x = torch.cat(parts, -1)
        return torch.nan_to_num(x, nan=0.0).to(torch.float32)

    def setpoint(self, q, u):
        """Joint setpoint (N, 6) for pre-squash actions ``u``: q + action_max tanh(u), in limits."""
        q = torch.as_tensor(q, dtype=self.dtype, device=self.device)
        step = self.action_max * torch.tanh(torch.as_tensor(u, dtype=self.dtype, device=self.device))
        return torch.max(torch.min(q + step, self.q_high), self.q_low)
