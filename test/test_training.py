"""PPO end to end: a tiny seeded training run improves on the untrained policy; GAE by hand."""
import torch

from dvrk_radioguide.control.policy_network import make_policy
from dvrk_radioguide.learning.ppo import PPOTrainer, gae
from dvrk_radioguide.learning.training_env import TrainingEnv, load_policy_config

torch.set_num_threads(1)

UPDATES = 12


#: A cheaper, easier setting for a test: sources at sigma 30 mm only, lighter Phase II refits.
FAST = {"hybrid": {"refit_every": 3, "refit_iterations": 5, "refit_restarts": 0}}


def _successes(policy, seed, steps=200, envs=32):
    """Phase II successes of the deterministic policy in a fresh seeded environment."""
    env = TrainingEnv(envs, seed=seed, controller_cfg=FAST, sigmas_mm=[30.0])
    x, need = env.reset()
    ok = 0
    ended = 0
    for _ in range(steps):
        with torch.no_grad():
            u = policy.model.mean(x)
        x, need, r, done, info = env.step(u)
        ok += int(info["success"][done].sum())
        ended += int(done.sum())
    return ok, ended


def test_short_training_improves_on_the_untrained_policy():
    pc = load_policy_config()
    pc["ppo"]["rollout_steps"] = 32
    pc["ppo"]["learning_rate"] = 1e-3
    policy = make_policy(pc["observation"], pc["network"], seed=1)
    before, _ = _successes(policy, seed=9)
    env = TrainingEnv(64, seed=1, policy_config=pc, controller_cfg=FAST, sigmas_mm=[30.0])
    trainer = PPOTrainer(env, policy, pc["ppo"], seed=1)
    for _ in range(UPDATES):
        buf, last, stats = trainer.collect()
        info = trainer.update(buf, last)
        assert info["samples"] == int(buf["valid"].sum())
    after, ended = _successes(policy, seed=9)
    # The untrained mean action is ~0 (output layer gain 0.01): it finds only the sources that
    # Phase I already reached. After UPDATES updates (64 arms x 32 steps each) it heads for them.
    assert after >= before + 5, (before, after, ended)


def test_gae_cuts_at_done_and_skips_invalid_steps():
    gamma, lam = 0.9, 0.5
    r = torch.tensor([[1.0], [2.0], [0.0], [3.0]])
    v = torch.tensor([[0.5], [1.0], [9.0], [2.0]])
    done = torch.tensor([[False], [True], [False], [False]])
    valid = torch.tensor([[True], [True], [False], [True]])
    last = torch.tensor([4.0])
    adv, ret = gae(r, v, done, valid, last, gamma, lam)
    d3 = 3.0 + gamma * 4.0 - 2.0
    d1 = 2.0 - 1.0                      # terminal: no bootstrap
    d0 = 1.0 + gamma * 1.0 - 0.5
    assert adv[3, 0].item() == torch.tensor(d3).item()
    assert adv[2, 0].item() == 0.0      # invalid step: no advantage, no influence
    assert abs(adv[1, 0].item() - d1) < 1e-6
    assert abs(adv[0, 0].item() - (d0 + gamma * lam * d1)) < 1e-6
    assert torch.allclose(ret, adv + v)
