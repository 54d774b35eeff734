"""The batched PPO training environment: simulator + robot-side observation + the hybrid controller.

Each of the N arms plays hybrid episodes exactly as the evaluation and the robot node do: the
simulator (``sim.BatchedSimulator``) gives raw joints and readings, ``ObservationBuilder``
makes the ``Observation``, and a ``HybridController`` (the very class ``make_controller
('hybrid', ...)`` returns) runs Phase I, the hand-over, the refits, the stop rule and the
policy observation. The trainer only supplies the policy's actions for the arms in Phase II.

``reset() -> (x, need)``; ``step(u) -> (x, need, reward, done, info)``: ``u`` (N, 6) pre-squash
actions for the arms where ``need`` was true; ``reward``/``done`` (N,) belong to that
transition (zero/false elsewhere). A Phase II episode ends (``done``) on success (tip within 5
mm), a tracking fault, the Phase II step cap, or the stop rule's declaration. Ended arms are
reset at once (a declared arm idles one cycle first: the declaration comes from the next
cycle's ``prepare``), start Phase I again inside the environment, and come back to the trainer
when their Phase II starts.

Targets: a pool per spread drawn with ``EpisodeSetup.draw_targets`` at seed 1000 + seed (the
evaluation uses seed 0), each episode drawing its spread from ``sigmas_mm`` and a target from
that pool.
"""
import numpy as np
import torch

from .. import paths
from ..control.protocol import NOISE_NAMES
from ..sim import episodes as episodes_mod
from ..config import Field, load_config
from ..probe.cps_filter import BatchedCpsKalman
from ..control.modes import controller_config
from ..control.observation import ObservationBuilder
from ..control.policy_network import NETWORK_SCHEMA
from ..control.policy_observation import OBSERVATION_SCHEMA
from ..control.policy_modes import HybridController
from .ppo import PPO_SCHEMA
from .rewards import REWARD_SCHEMA, Reward
from ..sim.simulator import BatchedSimulator, default_kinematics

TRAINING_SCHEMA = {
    "envs": Field(int, 256, "simulated arms", low=1, high=1000000),
    "sigmas_mm": Field(list, [30.0, 50.0, 70.0], "spreads an episode draws from (mm)", low=0.0),
    "noise": Field(str, "paper", "noise setting", choices=NOISE_NAMES),
    "target_pool": Field(int, 4096, "targets drawn per spread in advance", low=1, high=10000000),
}

POLICY_CONFIG = "policy.yaml"


def policy_schemas():
    return {"observation": OBSERVATION_SCHEMA, "network": NETWORK_SCHEMA, "reward": REWARD_SCHEMA,
            "ppo": PPO_SCHEMA, "training": TRAINING_SCHEMA}


def load_policy_config(path=None):
    """config/policy.yaml (or ``path``), validated: section -> values."""
    path = paths.config_file(POLICY_CONFIG) if path is None else path
    return load_config(path, policy_schemas())


class TrainingEnv:
    """N arms of hybrid episodes for PPO (see the module docstring)."""

    def __init__(self, n, reward="composite", seed=0, policy_config=None, controller_cfg=None, setup=None,
                 sigmas_mm=None, noise=None):
        self.n = int(n)
        pc = load_policy_config() if policy_config is None else policy_config
        self.pcfg = pc
        tr = pc["training"]
        setup = episodes_mod.EpisodeSetup.from_config() if setup is None else setup
        self.setup = setup
        self.setting = setup.noise_setting(tr["noise"] if noise is None else noise)
        params, noise_model = self.setting.params, self.setting.noise
        self.kin = default_kinematics(torch.float64, "cpu")
        self.sigmas = [float(s) for s in (tr["sigmas_mm"] if sigmas_mm is None else sigmas_mm)]
        self.rng = np.random.default_rng([int(seed), 77])
        pool = min(tr["target_pool"], max(64, 4 * self.n))
        self.pool = {s: setup.draw_targets(s, pool, 1000 + int(seed)) for s in self.sigmas}
        self.sim = BatchedSimulator(self.n, kinematics=self.kin, probe_params=params, noise=noise_model,
                                    q_start=setup.start_q, seed=episodes_mod.seed_for(1000 + int(seed), 0.0, 2))
        kalman = BatchedCpsKalman.from_config(self.n, noise=noise_model, like=torch.zeros(self.n, dtype=torch.float64))
        self.builder = ObservationBuilder(self.kin, kalman, dt=self.sim.control_period_s)
        ccfg = controller_config(controller_cfg)
        ccfg["hybrid"] = dict(ccfg["hybrid"], settle_distance_mm=0.0)  # the policy is trained without the settle
        self.ctrl = HybridController(self.n, self.kin, params, noise_model, ccfg,
                                     policy=None, obs_config=pc["observation"])
        self.obs_size = self.ctrl.features.size
        self.reward = Reward(reward, pc["reward"])
        self.contact = params.activity_scale * params.c1 * 0.5
        self.max_p2 = self.ctrl.max_phase2_steps
        z = lambda kind: torch.zeros(self.n, dtype=kind)  # noqa: E731
        self.ep_return = z(torch.float64)
        self.idle = z(torch.bool)
        self.need = z(torch.bool)
        self.obs = None

    def _draw(self, k):
        sig = self.rng.choice(len(self.sigmas), size=k)
        idx = self.rng.integers(0, len(next(iter(self.pool.values()))), size=k)
        out = np.stack([self.pool[self.sigmas[s]][i] for s, i in zip(sig, idx)]) if k else np.zeros((0, 3))
        return torch.as_tensor(out, dtype=torch.float64)

    def reset(self):
        q, cps = self.sim.reset(targets=self._draw(self.n))
        self.obs = self.builder.reset(q, cps)
        self.ctrl.reset(self.obs)
        self.ep_return.zero_()
        self.idle.zero_()
        x, self.need = self.ctrl.prepare(self.obs)
        return x, self.need.clone()

    def step(self, u):
        ctrl = self.ctrl
        need = self.need
        prev_cps = self.obs.cps_raw
        decision = ctrl.command(u)
        self.last_decision = decision
        q, cps, info = self.sim.step(decision.q_setpoint)
        obs = self.builder.build(q, cps)
        step_norm = obs.qd * self.sim.control_period_s / ctrl.features.action_max
        fault = info["fault"]
        r, success = self.reward(info["distance_mm"], cps, prev_cps, step_norm, fault, self.contact)
        capped = need & (ctrl.p2_steps >= self.max_p2)
        term = need & (success | fault | capped)
        reset = term | fault | self.idle
        r = torch.where(need, r, torch.zeros_like(r))
        self.ep_return += r
        ended_return = self.ep_return.clone()
        ended_len = ctrl.p2_steps.clone()
        if bool(reset.any()):
            q, cps = self.sim.reset(mask=reset, targets=self._fill(reset))
            obs = self.builder.reset(q, cps, mask=reset)
            ctrl.reset(obs, mask=reset)
        self.obs = obs
        x, need_next = ctrl.prepare(obs)
        declared = need & ~term & ctrl.done
        done = term | declared
        self.idle = ctrl.done.clone()
        self.ep_return = torch.where(done | reset, torch.zeros_like(self.ep_return), self.ep_return)
        self.need = need_next
        info = {"success": success & need, "done": done, "return": ended_return, "length": ended_len,
                "declared": declared, "fault": fault & need, "capped": capped}
        return x, need_next.clone(), r.to(torch.float32), done, info

    def _fill(self, mask):
        targets = self.sim.target.clone()
        k = int(mask.sum())
        targets[mask] = self._draw(k)
        return targets
