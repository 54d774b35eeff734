"""The Phase II policy: its observation vector, the actor-critic network and its file format.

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

File (``save_policy``/``load_policy``): ``torch.save`` of {"state_dict": tensors, "meta": the
metadata as a JSON string} with the zipfile format, so torch 1.13 and 2.x read it; loaded with
``weights_only=True`` where the torch version has it (torch 1.13's weights-only unpickler reads
no floats, hence the string; files with a metadata dict, written before, load on torch >= 2.0).
``scripts/check_policy_old_torch.py`` compares the actions under another torch.
"""
import json
import math
import os

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

from ..robot import psm_model
from ..config import Field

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

NETWORK_SCHEMA = {
    "hidden": Field(list, [64, 64], "hidden layer sizes of actor and critic (tanh)", low=1, high=4096),
    "log_std_init": Field(float, -0.5, "initial log standard deviation of the Gaussian policy", low=-10.0, high=2.0),
}

SIGNAL_FLOOR = 1e-4  # signal fractions below this read as this (log10 -> -4)


class PolicyError(ValueError):
    """A policy file or observation that cannot be used; the message names the file and the fix."""


def observation_size(history_steps):
    k = int(history_steps)
    return 6 + 6 + k + 1 + 3 * (k - 1) + 3 + 3 + 1 + 1 + 1 + 2 + 1 + 18


def signal_feature(cps, params, activity):
    """log10 of the signal fraction (cps - b C2) / (s C1 / 2), mapped so 1e-4 -> 0 and 1 -> 1."""
    contact = (activity * params.c1 * 0.5).clamp_min(1e-12)
    frac = ((cps - params.background_cps) / contact).clamp(SIGNAL_FLOOR, 10.0)
    return torch.log10(frac) / 4.0 + 1.0


class PolicyObservation(object):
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


def _mlp(sizes, out, out_gain):
    layers, prev = [], sizes[0]
    for h in sizes[1:]:
        lin = nn.Linear(prev, h)
        nn.init.orthogonal_(lin.weight, math.sqrt(2.0))
        nn.init.zeros_(lin.bias)
        layers += [lin, nn.Tanh()]
        prev = h
    last = nn.Linear(prev, out)
    nn.init.orthogonal_(last.weight, out_gain)
    nn.init.zeros_(last.bias)
    layers.append(last)
    return nn.Sequential(*layers)


class ActorCritic(nn.Module):
    """Gaussian policy over pre-squash actions u (state-independent log std) and a value head."""

    def __init__(self, obs_size, act_size=6, hidden=(64, 64), log_std_init=-0.5):
        super(ActorCritic, self).__init__()
        hidden = [int(h) for h in hidden]
        self.obs_size, self.act_size = int(obs_size), int(act_size)
        self.actor = _mlp([self.obs_size] + hidden, self.act_size, 0.01)
        self.critic = _mlp([self.obs_size] + hidden, 1, 1.0)
        self.log_std = nn.Parameter(torch.full((self.act_size,), float(log_std_init)))

    def mean(self, x):
        return self.actor(x)

    def value(self, x):
        return self.critic(x).squeeze(-1)

    def distribution(self, x):
        mu = self.actor(x)
        return torch.distributions.Normal(mu, self.log_std.exp().expand_as(mu))


class Policy(object):
    """A loaded (or freshly made) policy: the network plus the metadata it was trained with."""

    def __init__(self, model, meta):
        self.model = model
        self.meta = dict(meta)
        self.obs_config = dict(meta["observation"])
        self.obs_size = int(meta["obs_size"])

    @torch.no_grad()
    def act(self, x):
        """Deterministic pre-squash action (the Gaussian's mean) for observations x (N, size)."""
        if x.dim() != 2 or x.shape[1] != self.obs_size:
            raise PolicyError("policy %s expects observations of size %d, got shape %s"
                              % (self.meta.get("path", "<memory>"), self.obs_size, tuple(x.shape)))
        return sequential_forward(self.model.actor, x)


def sequential_forward(seq, x):
    """``seq(x)`` for an ``nn.Sequential``, calling ``F.linear`` and ``torch.tanh`` for its Linear
    and Tanh layers: the very functions those modules' ``forward`` calls (the same result, to the
    bit), without the module-call machinery, which is most of the time of our small MLP at a
    batch of one. Other layers (and modules with hooks) are called as modules."""
    for layer in seq:
        kind = type(layer)
        if kind is nn.Linear and not layer._forward_hooks and not layer._forward_pre_hooks:
            x = F.linear(x, layer.weight, layer.bias)
        elif kind is nn.Tanh and not layer._forward_hooks and not layer._forward_pre_hooks:
            x = torch.tanh(x)
        else:
            x = layer(x)
    return x


def make_policy(obs_config, network_config=None, seed=0):
    """A new, untrained ``Policy`` for this observation config (seeded initialisation)."""
    network_config = dict(NETWORK_SCHEMA_DEFAULTS, **(network_config or {}))
    size = observation_size(obs_config["history_steps"])
    gen_state = torch.random.get_rng_state()
    torch.manual_seed(int(seed))
    model = ActorCritic(size, 6, network_config["hidden"], network_config["log_std_init"])
    torch.random.set_rng_state(gen_state)
    meta = {"obs_size": size, "act_size": 6, "observation": _jsonable(obs_config),
            "network": _jsonable(network_config), "code_version": CODE_VERSION}
    return Policy(model, meta)


NETWORK_SCHEMA_DEFAULTS = {k: f.default for k, f in NETWORK_SCHEMA.items()}


def _jsonable(d):
    return json.loads(json.dumps(d))


def save_policy(policy, path, extra_meta=None):
    """Write ``policy`` to ``path`` (tensors + JSON-like metadata, zipfile format)."""
    meta = dict(policy.meta)
    meta.pop("path", None)
    if extra_meta:
        meta.update(_jsonable(extra_meta))
    state = {k: v.detach().cpu().clone() for k, v in policy.model.state_dict().items()}
    d = os.path.dirname(os.path.abspath(path))
    if not os.path.isdir(d):
        os.makedirs(d)
    # The metadata as one JSON string: torch 1.13's weights-only unpickler reads no floats (its
    # BINFLOAT opcode came in torch 2.0), and a string it reads (load_policy takes both forms).
    torch.save({"state_dict": state, "meta": json.dumps(_jsonable(meta), sort_keys=True)}, path,
               _use_new_zipfile_serialization=True)


def _torch_load(path):
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except TypeError:  # torch older than 1.13: no weights_only
        return torch.load(path, map_location="cpu")


def load_policy(path, expect_obs_size=None):
    """Read a policy file; ``PolicyError`` naming the file for a missing, corrupt or mismatched one."""
    path = os.fspath(path)
    fix = "retrain it with scripts/train_policy.py (docs/policy.md) or point the policy_path setting at a valid file"
    if not os.path.isfile(path):
        raise PolicyError("policy file %s does not exist; %s" % (path, fix))
    try:
        data = _torch_load(path)
    except Exception as exc:  # a corrupt zip, a pickle weights_only refuses, ...
        raise PolicyError("policy file %s cannot be read (%s: %s); %s" % (path, type(exc).__name__, exc, fix))
    if not isinstance(data, dict) or "state_dict" not in data or "meta" not in data:
        raise PolicyError("policy file %s does not hold a policy (state_dict + meta); %s" % (path, fix))
    meta = data["meta"]
    if isinstance(meta, str):  # files written since the metadata became a JSON string
        try:
            meta = json.loads(meta)
        except ValueError as exc:
            raise PolicyError("policy file %s: its metadata is not valid JSON (%s); %s" % (path, exc, fix))
    try:
        obs_cfg = meta["observation"]
        size = int(meta["obs_size"])
        version = int(meta.get("code_version", -1))
    except (KeyError, TypeError, ValueError) as exc:
        raise PolicyError("policy file %s has incomplete metadata (%s); %s" % (path, exc, fix))
    if version != CODE_VERSION:
        raise PolicyError("policy file %s was made for observation layout version %d, this code has %d; %s"
                          % (path, version, CODE_VERSION, fix))
    if size != observation_size(obs_cfg["history_steps"]):
        raise PolicyError("policy file %s: obs_size %d does not match its history_steps %r; %s"
                          % (path, size, obs_cfg["history_steps"], fix))
    if expect_obs_size is not None and size != int(expect_obs_size):
        raise PolicyError("policy file %s expects observations of size %d, the controller builds %d; %s"
                          % (path, size, int(expect_obs_size), fix))
    net = dict(NETWORK_SCHEMA_DEFAULTS, **meta.get("network", {}))
    model = ActorCritic(size, int(meta.get("act_size", 6)), net["hidden"], net["log_std_init"])
    try:
        model.load_state_dict(data["state_dict"])
    except (RuntimeError, KeyError, TypeError) as exc:
        raise PolicyError("policy file %s: its weights do not fit the network its metadata describes (%s); %s"
                          % (path, str(exc).splitlines()[0], fix))
    for name, value in model.state_dict().items():
        if not bool(torch.isfinite(value).all()):
            raise PolicyError("policy file %s: weights %s are not finite; %s" % (path, name, fix))
    model.eval()
    meta = dict(meta)
    meta["path"] = path
    return Policy(model, meta)


def policy_summary(policy):
    """Parameters and metadata, for logs."""
    n = sum(int(np.prod(p.shape)) for p in policy.model.parameters())
    return "%d parameters, obs %d, hidden %s" % (n, policy.obs_size, policy.meta.get("network", {}).get("hidden"))
