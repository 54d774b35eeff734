"""A compact PPO (clipped objective, GAE, minibatch epochs, Adam), written for ``TrainingEnv``.

Our own rather than a library's: the environment hands over only the arms in Phase II
(``need``), so a rollout is a (T, N) grid with a validity mask; a step is valid when its arm
took a policy action. An arm's Phase II steps are contiguous and end with ``done``, so GAE runs
backwards over the grid with the invalid steps cutting the chain. The cap on Phase II steps is
treated as terminal. Everything is seeded (``torch.Generator`` for the action noise and the
minibatch order).
"""
import time

import torch

from ..config import Field

PPO_SCHEMA = {
    "gamma": Field(float, 0.99, "discount", low=0.0, high=1.0),
    "gae_lambda": Field(float, 0.95, "GAE lambda", low=0.0, high=1.0),
    "clip": Field(float, 0.2, "clip range of the probability ratio", low=0.0, high=10.0),
    "epochs": Field(int, 4, "passes over a rollout", low=1, high=100),
    "minibatches": Field(int, 4, "minibatches per pass", low=1, high=1000),
    "learning_rate": Field(float, 3e-4, "Adam learning rate", low=0.0, high=1.0),
    "value_coef": Field(float, 0.5, "weight of the value loss", low=0.0, high=100.0),
    "entropy_coef": Field(float, 0.0, "weight of the entropy bonus", low=0.0, high=100.0),
    "max_grad_norm": Field(float, 0.5, "gradient norm clip", low=0.0, high=1e6),
    "rollout_steps": Field(int, 32, "environment steps per update", low=1, high=100000),
}


def gae(rewards, values, dones, valid, last_values, gamma, lam):
    """Advantages and returns (T, N) for a masked rollout; ``last_values`` (N,) bootstrap step T
    (0 where that step is not valid)."""
    t_len = rewards.shape[0]
    adv = torch.zeros_like(rewards)
    next_adv = torch.zeros_like(last_values)
    next_value = last_values
    for t in range(t_len - 1, -1, -1):
        cont = 1.0 - dones[t].to(rewards.dtype)
        delta = rewards[t] + gamma * next_value * cont - values[t]
        a = delta + gamma * lam * cont * next_adv
        a = torch.where(valid[t], a, torch.zeros_like(a))
        adv[t] = a
        next_adv = a
        next_value = torch.where(valid[t], values[t], torch.zeros_like(values[t]))
    return adv, adv + values


class PPOTrainer:
    """Rollouts on ``env`` with ``policy.model`` (an ``ActorCritic``), then PPO updates."""

    def __init__(self, env, policy, config, seed=0):
        self.env, self.policy, self.model = env, policy, policy.model
        self.cfg = dict(config)
        self.gen = torch.Generator()
        self.gen.manual_seed(int(seed) * 7919 + 11)
        self.opt = torch.optim.Adam(self.model.parameters(), lr=self.cfg["learning_rate"], eps=1e-5)
        self.x, self.need = env.reset()
        self.env_steps = 0
        self.transitions = 0
        self.sim_time = 0.0

    def collect(self):
        """One rollout: (T, N) tensors and the ended episodes' statistics."""
        env, model, T = self.env, self.model, self.cfg["rollout_steps"]
        n, d = env.n, env.obs_size
        buf = {"x": torch.zeros(T, n, d), "u": torch.zeros(T, n, 6), "logp": torch.zeros(T, n),
               "v": torch.zeros(T, n), "r": torch.zeros(T, n), "done": torch.zeros(T, n, dtype=torch.bool),
               "valid": torch.zeros(T, n, dtype=torch.bool)}
        ended = {"success": [], "length": [], "return": []}
        t0 = time.perf_counter()
        for t in range(T):
            with torch.no_grad():
                mu = model.mean(self.x)
                std = model.log_std.exp()
                u = mu + std * torch.randn(mu.shape, generator=self.gen)
                logp = torch.distributions.Normal(mu, std).log_prob(u).sum(-1)
                v = model.value(self.x)
            buf["x"][t], buf["u"][t], buf["logp"][t], buf["v"][t] = self.x, u, logp, v
            buf["valid"][t] = self.need
            x, need, r, done, info = env.step(u)
            buf["r"][t], buf["done"][t] = r, done
            if bool(done.any()):
                ended["success"].append(info["success"][done])
                ended["length"].append(info["length"][done])
                ended["return"].append(info["return"][done])
            self.x, self.need = x, need
        self.sim_time += time.perf_counter() - t0
        with torch.no_grad():
            last = torch.where(self.need, model.value(self.x), torch.zeros(n))
        self.env_steps += T * n
        self.transitions += int(buf["valid"].sum())
        stats = {k: (torch.cat(v).double() if v else torch.zeros(0, dtype=torch.float64)) for k, v in ended.items()}
        return buf, last, stats

    def update(self, buf, last):
        cfg = self.cfg
        adv, ret = gae(buf["r"], buf["v"], buf["done"], buf["valid"], last, cfg["gamma"], cfg["gae_lambda"])
        mask = buf["valid"].reshape(-1)
        x = buf["x"].reshape(-1, buf["x"].shape[-1])[mask]
        u = buf["u"].reshape(-1, 6)[mask]
        logp_old = buf["logp"].reshape(-1)[mask]
        adv = adv.reshape(-1)[mask]
        ret = ret.reshape(-1)[mask]
        m = x.shape[0]
        info = {"policy_loss": 0.0, "value_loss": 0.0, "approx_kl": 0.0, "samples": m}
        if m < 2:
            return info
        adv = (adv - adv.mean()) / (adv.std() + 1e-8)
        mb = max(1, m // cfg["minibatches"])
        count = 0
        for _ in range(cfg["epochs"]):
            perm = torch.randperm(m, generator=self.gen)
            for start in range(0, m - mb + 1, mb):
                idx = perm[start:start + mb]
                dist = self.model.distribution(x[idx])
                logp = dist.log_prob(u[idx]).sum(-1)
                ratio = torch.exp(logp - logp_old[idx])
                a = adv[idx]
                pl = -torch.min(ratio * a, ratio.clamp(1 - cfg["clip"], 1 + cfg["clip"]) * a).mean()
                vl = 0.5 * (self.model.value(x[idx]) - ret[idx]).pow(2).mean()
                ent = dist.entropy().sum(-1).mean()
                loss = pl + cfg["value_coef"] * vl - cfg["entropy_coef"] * ent
                self.opt.zero_grad()
                loss.backward()
                torch.nn.utils.clip_grad_norm_(self.model.parameters(), cfg["max_grad_norm"])
                self.opt.step()
                with torch.no_grad():
                    info["approx_kl"] += float((logp_old[idx] - logp).mean())
                info["policy_loss"] += float(pl.detach())
                info["value_loss"] += float(vl.detach())
                count += 1
        for k in ("policy_loss", "value_loss", "approx_kl"):
            info[k] /= max(count, 1)
        return info
