"""The Phase II policy: its file format, the observation shared by training and the robot node,
the reward variants, and a small seeded evaluation of the shipped policy."""
import json
import math

import pytest
import torch

from dvrk_radioguide.sim import episodes
from dvrk_radioguide.control.controller import PHASE_POLICY, PHASE_SCAN
from dvrk_radioguide.sim.evaluation import run_episodes, score
from dvrk_radioguide.control.modes import load_controller_config, make_controller
from dvrk_radioguide.control.policy_file import load_policy, save_policy
from dvrk_radioguide.control.policy_network import PolicyError, make_policy
from dvrk_radioguide.control.policy_observation import CODE_VERSION, observation_size
from dvrk_radioguide.control.policy_modes import HybridController
from dvrk_radioguide.paths import package_file
from dvrk_radioguide.learning.rewards import REWARD_SCHEMA, Reward, RewardError
from dvrk_radioguide.sim.simulator import default_kinematics
from dvrk_radioguide.learning.training_env import TrainingEnv, load_policy_config

torch.set_num_threads(1)

SHIPPED = package_file("policies", "hybrid_ppo.pt")


@pytest.fixture(scope="module")
def pcfg():
    return load_policy_config()


# -- the file ---------------------------------------------------------------------------------

def test_shipped_policy_loads_also_with_weights_only():
    policy = load_policy(SHIPPED)
    assert policy.obs_size == observation_size(policy.obs_config["history_steps"])
    assert policy.meta["code_version"] == CODE_VERSION
    raw = torch.load(SHIPPED, map_location="cpu", weights_only=True)  # tensors and plain metadata only
    assert set(raw) == {"state_dict", "meta"}
    assert all(isinstance(v, torch.Tensor) for v in raw["state_dict"].values())
    x = torch.zeros(3, policy.obs_size)
    u = policy.act(x)
    assert u.shape == (3, 6) and bool(torch.isfinite(u).all())


def test_saved_policy_round_trips_with_weights_only(tmp_path, pcfg):
    policy = make_policy(pcfg["observation"], pcfg["network"], seed=3)
    with torch.no_grad():
        for p in policy.model.parameters():
            p.add_(0.1 * torch.randn(p.shape, generator=torch.Generator().manual_seed(1)))
    path = str(tmp_path / "p.pt")
    save_policy(policy, path, extra_meta={"note": "test"})
    again = load_policy(path)
    x = torch.randn(5, policy.obs_size, generator=torch.Generator().manual_seed(2))
    assert torch.equal(policy.act(x), again.act(x))
    assert again.meta["note"] == "test"
    torch.load(path, map_location="cpu", weights_only=True)


def test_metadata_is_stored_as_json_text_and_dict_files_still_load(tmp_path, pcfg):
    # torch 1.13's weights-only unpickler reads no floats: the metadata goes in as one string
    # (scripts/check_policy_old_torch.py runs the file under the old torch itself)
    policy = make_policy(pcfg["observation"], pcfg["network"], seed=4)
    path = str(tmp_path / "p.pt")
    save_policy(policy, path)
    raw = torch.load(path, map_location="cpu", weights_only=True)
    assert set(raw) == {"state_dict", "meta"} and isinstance(raw["meta"], str)
    assert json.loads(raw["meta"])["obs_size"] == policy.obs_size
    old = str(tmp_path / "dict.pt")  # the earlier form: the metadata as a dict
    torch.save({"state_dict": raw["state_dict"], "meta": json.loads(raw["meta"])}, old)
    x = torch.randn(3, policy.obs_size, generator=torch.Generator().manual_seed(5))
    assert torch.equal(load_policy(old).act(x), load_policy(path).act(x))
    raw["meta"] = "{not json"
    torch.save(raw, old)
    with pytest.raises(PolicyError, match="dict.pt.*not valid JSON"):
        load_policy(old)


def test_missing_and_corrupt_files_give_policy_error(tmp_path):
    missing = str(tmp_path / "nothing.pt")
    with pytest.raises(PolicyError, match="nothing.pt.*does not exist.*train_policy.py"):
        load_policy(missing)
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"this is not a zip file")
    with pytest.raises(PolicyError, match="bad.pt.*cannot be read"):
        load_policy(str(bad))
    half = tmp_path / "half.pt"
    half.write_bytes(open(SHIPPED, "rb").read()[:200])
    with pytest.raises(PolicyError, match="half.pt"):
        load_policy(str(half))


def test_mismatched_policy_gives_policy_error(tmp_path, pcfg):
    policy = make_policy(pcfg["observation"], pcfg["network"], seed=0)
    path = str(tmp_path / "wrong.pt")
    save_policy(policy, path, extra_meta={"obs_size": policy.obs_size + 1})
    with pytest.raises(PolicyError, match="wrong.pt.*obs_size"):
        load_policy(path)
    save_policy(policy, path)
    with pytest.raises(PolicyError, match="size %d.*controller builds 12" % policy.obs_size):
        load_policy(path, expect_obs_size=12)
    # a policy trained with another history length does not fit a controller built for k = 4
    other = make_policy(dict(pcfg["observation"], history_steps=6), pcfg["network"], seed=0)
    setup = episodes.EpisodeSetup.from_config()
    s = setup.noise_setting("paper")
    kin = default_kinematics()
    with pytest.raises(PolicyError, match="expects observations of size"):
        HybridController(1, kin, s.params, s.noise, load_controller_config(), policy=other,
                         obs_config=pcfg["observation"])
    with pytest.raises(PolicyError, match="expects observations of size"):
        policy.act(torch.zeros(1, policy.obs_size + 2))


# -- one observation for training and the robot node -------------------------------------------

def test_training_env_and_robot_controller_build_the_same_observation():
    """The robot node's controller (make_controller('hybrid', ...)) fed the training env's
    observations builds bit-identical policy observations and, for the same actions, sends the
    same setpoints (except while it settles, which training leaves to the policy)."""
    env = TrainingEnv(2, seed=5)
    robot = make_controller("hybrid", 2, env.kin, env.setting.params, env.setting.noise)
    policy = robot.policy
    x_env, need = env.reset()
    robot.reset(env.obs)
    x_rob, need_rob = robot.prepare(env.obs)
    phases = []
    for t in range(200):  # through Phase I (52 to 130 steps) into Phase II
        assert torch.equal(x_env, x_rob), "step %d" % t
        assert torch.equal(need, need_rob)
        u = policy.act(x_env)
        d_rob = robot.command(u)
        x_env, need, r, done, info = env.step(u)
        same = ~robot.settle
        assert torch.equal(d_rob.q_setpoint[same], env.last_decision.q_setpoint[same])
        phases.extend(d_rob.phase.tolist())
        if bool(done.any()) or bool(robot.settle.any()):
            break
        x_rob, need_rob = robot.prepare(env.obs)
    assert PHASE_SCAN in phases and phases.count(PHASE_POLICY) >= 3


def test_observation_does_not_depend_on_the_activity():
    """Same geometry, readings scaled with the activity: the policy sees the same vector."""
    from dvrk_radioguide.control.policy_observation import PolicyObservation
    from dvrk_radioguide.control.controller import Observation
    from dvrk_radioguide.control.angle_module import AngleEstimate

    pc = load_policy_config()
    kin = default_kinematics()
    setup = episodes.EpisodeSetup.from_config()
    q = torch.tensor([[0.1, -0.05, 0.09, 0.2, 0.1, -0.1]], dtype=torch.float64)
    tip, axis = kin.probe_tip_axis(q)
    xs = []
    for scale in (1.0, 4.0):
        params = setup.noise_setting("paper", activity_scale=scale).params
        b = params.background_cps
        signal = torch.tensor([3.0], dtype=torch.float64) * scale
        obs = Observation(q, torch.zeros_like(q), tip, axis, signal + b, 0.5 * signal + b, torch.zeros(1, dtype=torch.long))
        est = AngleEstimate(tip + torch.tensor([[0.01, 0.0, -0.02]], dtype=torch.float64),
                            torch.tensor([1.3 * scale], dtype=torch.float64), torch.eye(3)[None], torch.tensor([2.0]),
                            torch.tensor([0.3]), torch.tensor([22.0]), torch.tensor([1.0]), torch.tensor([60]),
                            torch.tensor([True]))
        po = PolicyObservation(1, kin, params, pc["observation"])
        po.reset(obs)
        xs.append(po.build(obs, est, torch.tensor([True])))
    assert torch.allclose(xs[0], xs[1], atol=1e-6)


# -- rewards -----------------------------------------------------------------------------------

def _reward(name, **over):
    cfg = {k: f.default for k, f in REWARD_SCHEMA.items()}
    cfg.update(over)
    return Reward(name, cfg)


def test_reward_variants_on_hand_made_cases():
    d = torch.tensor([100.0, 100.0, 4.0, 50.0], dtype=torch.float64)
    cps = torch.tensor([10.0, 1.0, 50.0, 1.0], dtype=torch.float64)
    prev = torch.tensor([1.0, 10.0, 40.0, 1.0], dtype=torch.float64)
    step = torch.zeros(4, 6, dtype=torch.float64)
    step[3] = 1.0
    fault = torch.tensor([False, False, False, True])
    contact = 90.0
    comp, succ = _reward("composite")(d, cps, prev, step, fault, contact)
    assert succ.tolist() == [False, False, True, False]
    # distance -100/100 = -1; signal 0.1 * 9/90 = +0.01
    assert comp[0].item() == pytest.approx(-1.0 + 0.01)
    assert comp[1].item() == pytest.approx(-1.0 - 0.01)
    assert comp[2].item() == pytest.approx(-0.04 + 0.1 * 10 / 90 + 10.0)
    assert comp[3].item() == pytest.approx(-0.5 - 0.01 * 1.0 - 10.0)  # speed penalty and fault
    dist, _ = _reward("distance")(d, cps, prev, step, fault, contact)
    assert dist[0].item() == pytest.approx(-1.0) and dist[1].item() == pytest.approx(-1.0)
    sig, _ = _reward("signal")(d, cps, prev, step, fault, contact)
    assert sig[0].item() == pytest.approx(9.0 / 90.0) and sig[1].item() == pytest.approx(-9.0 / 90.0)
    # the signal term is per contact rate: 4x activity, 4x readings -> the same reward
    sig4, _ = _reward("signal")(d, 4 * cps, 4 * prev, step, fault, 4 * contact)
    assert torch.allclose(sig, sig4)
    with pytest.raises(RewardError, match="not one of"):
        _reward("speed")


# -- the shipped policy in the evaluation -----------------------------------------------------

def test_small_seeded_hybrid_evaluation_stays_above_its_floor():
    # Floor 0.9 at sigma 30 mm over 32 seeded episodes; the full 3200-run table gives the
    # figure itself (docs/results_paper.md).
    res = run_episodes("hybrid", 30.0, 32, seed=0)
    row = score(res, "hybrid", 30.0)
    assert row["success_rate"] >= 0.9
    assert row["phase1_steps_mean"] >= 52  # Phase I: at least two rounds of 26 steps
    assert row["fault_rate"] == 0.0
    assert row["selfstop_false"] <= 1


def test_drl_mode_runs_from_the_start_pose():
    res = run_episodes("drl", 30.0, 4, seed=0)
    assert (res.phase1_steps == 0).all()
    assert (res.phase2_steps > 0).all()
    assert not math.isnan(res.min_distance_mm.mean())
