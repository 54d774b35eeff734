"""Episode set-up (targets, seeds, noise settings) and the evaluation harness, end to end."""
import copy
import json
import math
import os
import subprocess
import sys

import numpy as np
import pytest
import torch
import yaml

from dvrk_radioguide import config, paths
from dvrk_radioguide.control import protocol
from dvrk_radioguide.robot import psm_model
from dvrk_radioguide.sim import episodes
from dvrk_radioguide.control.controller import PHASE_DONE, PHASE_POLICY, PHASE_SCAN, Controller, Decision
from dvrk_radioguide.control.modes import controller_config
from dvrk_radioguide.sim.evaluation import (END_CAP, END_DONE, END_FAULT, EvaluationError, build_parser,
                                        controller_config_for, difference_interval, mcnemar_exact_p, run_episodes,
                                        score, wilson_interval)
from dvrk_radioguide.robot.kinematics import PsmKinematics

ROOT = os.path.abspath(os.path.join(os.path.dirname(__file__), ".."))


@pytest.fixture(scope="module")
def setup():
    return episodes.EpisodeSetup.from_config()


def setup_with(**success):
    sections = config.load_config(paths.config_file(protocol.CONFIG_NAME), protocol.SCHEMAS)
    sections = copy.deepcopy(sections)
    sections["success"].update(success)
    return episodes.EpisodeSetup(sections)


# -- episodes --------------------------------------------------------------------------------------

def test_nominal_target_is_where_the_config_says(setup):
    pose = setup.start_pose()
    offset = setup.nominal_target() - pose[:3, 3]
    t = setup.sections["target"]
    assert np.linalg.norm(offset) * 1000.0 == pytest.approx(t["distance_mm"])
    angle = np.degrees(np.arccos(offset.dot(pose[:3, 2]) / np.linalg.norm(offset)))
    assert angle == pytest.approx(t["angle_deg"])
    # The start pose looks down the shaft (-z of PSM_base).
    assert np.allclose(pose[:3, 2], [0.0, 0.0, -1.0], atol=1e-12)
    assert setup.reachable(setup.nominal_target()[None]).all()


def test_targets_follow_the_spread_statistically(setup):
    # 2000 draws: the standard error of a per-axis standard deviation is sigma / sqrt(4000),
    # 1.6 % of sigma, so 5 % is about 3 standard errors; the mean's is sigma / sqrt(2000),
    # 0.67 mm at 30 mm, so 3 mm is about 4.5 standard errors.
    # The rejection of targets behind the detector face (min_depth_mm) truncates the spread along
    # the start axis (-z at the start pose), so the across-axis components (x, y) carry it whole.
    sigma, n = 30.0, 2000
    targets, draws = setup.draw_targets(sigma, n, seed=11, return_draws=True)
    offsets_mm = (targets - setup.nominal_target()) * 1000.0
    assert np.all(np.abs(offsets_mm[:, :2].std(axis=0) / sigma - 1.0) < 0.05)
    assert np.all(np.abs(offsets_mm[:, :2].mean(axis=0)) < 3.0)
    pose = setup.start_pose()
    depth_mm = (targets - pose[:3, 3]).dot(pose[:3, 2]) * 1000.0
    assert depth_mm.min() >= setup.sections["spread"]["min_depth_mm"]
    # The offsets come from the documented per-episode streams.
    for i in (0, 17, 1999):
        rng = np.random.default_rng([11, 30000, i])
        first = rng.standard_normal(3)
        if draws[i] == 1:
            assert np.allclose(offsets_mm[i], first * sigma)
    # Before any rejection, the 70 mm spread is isotropic with sigma 70 mm too.
    raw = np.stack([np.random.default_rng([3, 70000, i]).standard_normal(3) for i in range(n)]) * 70.0
    assert np.all(np.abs(raw.std(axis=0) / 70.0 - 1.0) < 0.05)


def test_every_target_is_reachable_and_away_from_the_start(setup):
    kdl = PsmKinematics.from_config()
    targets = setup.draw_targets(70.0, 40, seed=5)
    ok, q = setup.reachable(targets, return_q=True)
    assert ok.all()
    lower = psm_model.JOINT_LOWER + setup.joint_margin
    upper = psm_model.JOINT_UPPER - setup.joint_margin
    start_tip = setup.start_pose()[:3, 3]
    for target, joints in zip(targets, q):
        assert np.all((joints >= lower) & (joints <= upper))
        tip, _ = kdl.probe_tip_axis(joints)  # checked by KDL, not by the IK that found the joints
        assert np.linalg.norm(tip - target) < 1e-6
        assert np.linalg.norm(target - start_tip) >= setup.min_start_distance_m


def test_unreachable_and_too_close_points_are_refused(setup):
    start_tip = setup.start_pose()[:3, 3]
    points = np.array([[0.0, 0.0, -0.5],          # beyond the insertion range
                       [0.0, 0.0, -0.02],         # at the RCM, inside the shortest reach
                       [0.0, 0.0, 0.15],          # above the RCM, outside the patient
                       start_tip + [0.0, 0.002, 0.0],  # 2 mm from the start tip
                       setup.nominal_target()])
    assert setup.acceptable(points).tolist() == [False, False, False, False, True]


def test_same_seed_same_targets(setup):
    a, draws = setup.draw_targets(70.0, 20, seed=4, return_draws=True)
    assert draws.max() > 1  # some of these were redrawn, which must not break reproducibility
    b = setup.draw_targets(70.0, 20, seed=4)
    assert np.array_equal(a, b)
    assert np.array_equal(setup.draw_targets(70.0, 8, seed=4), a[:8])      # independent of n
    assert np.array_equal(setup.draw_targets(70.0, 5, seed=4, first=10), a[10:15])
    assert not np.allclose(setup.draw_targets(70.0, 20, seed=5), a)
    assert not np.allclose(setup.draw_targets(30.0, 20, seed=4), a)
    sampler = setup.target_sampler(70.0, seed=4)
    assert np.array_equal(torch.cat([sampler(12), sampler(8)]).numpy(), a)


def test_noise_settings(setup):
    paper = setup.noise_setting("paper")
    assert paper.noise.kind == "paper" and paper.params.activity_scale == 1.0
    poisson = setup.noise_setting("poisson", activity_scale=4.0, dwell_s=0.5)
    assert poisson.noise.kind == "poisson" and poisson.noise.dwell_s == 0.5
    assert poisson.params.activity_scale == 4.0 and poisson.activity_scale == 4.0
    with pytest.raises(protocol.ProtocolError, match="noise setting 'gauss'"):
        setup.noise_setting("gauss")
    with pytest.raises(config.ConfigError, match="dwell"):
        setup.noise_setting("poisson", dwell_s=0.0)


def test_episode_config_is_strict(tmp_path):
    with open(paths.config_file(protocol.CONFIG_NAME)) as stream:
        data = yaml.safe_load(stream)
    data["success"]["radius"] = 5.0
    path = tmp_path / "episodes.yaml"
    path.write_text(yaml.safe_dump(data))
    with pytest.raises(config.ConfigError, match="radius"):
        episodes.EpisodeSetup.from_config(str(path))


# -- scoring with scripted controllers -------------------------------------------------------------

class Scripted(Controller):
    """A test controller: per arm, ``plan(step)`` -> (joint setpoint, done, localized, phase)."""

    mode = "scripted"

    def __init__(self, n, plan):
        self.n, self.plan = n, plan
        self.step = torch.zeros(n, dtype=torch.long)
        self.start = None

    def reset(self, obs, mask=None):
        mask = torch.ones(self.n, dtype=torch.bool) if mask is None else mask
        self.step = torch.where(mask, torch.zeros_like(self.step), self.step)
        self.start = obs.q.clone() if self.start is None else torch.where(mask[:, None], obs.q, self.start)

    def act(self, obs):
        q, done, localized, phase = self.plan(self, obs)
        self.step = self.step + 1
        return Decision(q, done, localized, phase)


def factory_for(plan):
    def factory(mode, n, kinematics, probe_params, noise, config=None, device="cpu"):
        return Scripted(n, plan)
    return factory


def full(n, value, dtype=torch.long):
    return torch.full((n,), value, dtype=dtype)


def test_wilson_interval_matches_the_textbook_values():
    low, high = wilson_interval(8, 10)
    assert (low, high) == pytest.approx((0.4902, 0.9433), abs=1e-4)
    assert wilson_interval(0, 20)[0] == 0.0 and wilson_interval(20, 20)[1] == 1.0
    assert wilson_interval(0, 20)[1] == pytest.approx(0.1611, abs=1e-4)


def test_the_difference_interval_and_mcnemar_match_the_textbook_values():
    # Newcombe (1998), method 10, on two of its worked examples: 56/70 - 48/80 and 9/10 - 3/10
    assert difference_interval(56, 70, 48, 80) == pytest.approx((0.0524, 0.3339), abs=1e-4)
    assert difference_interval(9, 10, 3, 10) == pytest.approx((0.1705, 0.8090), abs=1e-4)
    # 8 of 8 against 7 of 8 is no evidence of a difference, though 1.0 is outside 7 of 8's interval
    low, high = difference_interval(8, 8, 7, 8)
    assert low < 0.0 < high and wilson_interval(7, 8)[1] < 1.0
    assert difference_interval(7, 8, 8, 8) == pytest.approx((-high, -low))
    assert all(math.isnan(v) for v in difference_interval(1, 0, 1, 2))
    # exact McNemar: 0 against 5 discordant pairs is 2 / 2^5; none discordant, no evidence
    assert mcnemar_exact_p(0, 5) == pytest.approx(0.0625)
    assert mcnemar_exact_p(5, 0) == mcnemar_exact_p(0, 5)
    assert mcnemar_exact_p(1, 6) == pytest.approx(2 * 8 / 128.0)
    assert mcnemar_exact_p(0, 0) == 1.0 and mcnemar_exact_p(3, 3) == 1.0


def test_an_arm_that_goes_to_the_source_succeeds_and_self_stops():
    setup = setup_with(max_phase1_steps=100)
    runs, seed, sigma, travel = 6, 2, 30.0, 20
    ok, goal = setup.reachable(setup.draw_targets(sigma, runs, seed), return_q=True)
    goal = torch.as_tensor(goal)

    def plan(ctl, obs):
        frac = ((ctl.step + 1).double() / travel).clamp(max=1.0)[:, None]
        q = ctl.start + frac * (goal - ctl.start)
        arrived = ctl.step >= travel + 3  # a few steps to settle on the source, then declare
        return q, arrived, arrived, torch.where(arrived, full(ctl.n, PHASE_DONE), full(ctl.n, PHASE_SCAN))

    res = run_episodes("scan", sigma, runs, seed, setup=setup, batch_size=runs, factory=factory_for(plan))
    row = score(res, "scan", sigma)
    assert ok.all() and row["success_rate"] == 1.0 and row["selfstop_true_rate"] == 1.0
    assert row["selfstop_false_rate"] == 0.0
    assert np.all(res.end_reason == END_DONE)
    assert np.all(res.hit_phase2 == 0) and np.all((res.hit_phase1 > 1) & (res.hit_phase1 <= travel + 3))
    assert np.all(res.declared_distance_mm < 1.0)


def test_a_declaration_far_from_the_source_is_a_false_positive():
    def plan(ctl, obs):
        yes = torch.ones(ctl.n, dtype=torch.bool)
        return obs.q, yes, yes, full(ctl.n, PHASE_DONE)

    res = run_episodes("scan", 30.0, 5, 0, setup=setup_with(), batch_size=5, factory=factory_for(plan))
    row = score(res, "scan", 30.0)
    assert row["success_rate"] == 0.0 and row["selfstop_false_rate"] == 1.0 and row["selfstop_true_rate"] == 0.0
    assert np.all(res.steps == 0) and np.all(res.declared_distance_mm >= 5.0)


def test_step_caps_and_faults_end_episodes_as_failures():
    def hold(phase):
        def plan(ctl, obs):
            no = torch.zeros(ctl.n, dtype=torch.bool)
            return ctl.start, no, no, full(ctl.n, phase)
        return plan

    res = run_episodes("scan", 30.0, 3, 0, setup=setup_with(max_phase1_steps=7), batch_size=3,
                       factory=factory_for(hold(PHASE_SCAN)))
    assert np.all(res.end_reason == END_CAP) and np.all(res.phase1_steps == 7) and not res.success.any()
    res = run_episodes("scan", 30.0, 3, 0, setup=setup_with(max_phase2_steps=9), batch_size=3,
                       factory=factory_for(hold(PHASE_POLICY)))
    assert np.all(res.end_reason == END_CAP) and np.all(res.phase2_steps == 9)

    def jump(ctl, obs):
        q = ctl.start.clone()
        q[:, 2] += 0.1  # 1 m/s of insertion: a tracking fault
        no = torch.zeros(ctl.n, dtype=torch.bool)
        return q, no, no, full(ctl.n, PHASE_SCAN)

    res = run_episodes("scan", 30.0, 2, 0, setup=setup_with(), batch_size=2, factory=factory_for(jump))
    assert np.all(res.end_reason == END_FAULT) and np.all(res.steps == 1) and not res.success.any()


def test_a_hit_after_the_phase2_limit_does_not_count():
    setup = setup_with(max_phase2_steps=12)
    runs, seed, sigma = 4, 1, 30.0
    _, goal = setup.reachable(setup.draw_targets(sigma, runs, seed), return_q=True)
    goal = torch.as_tensor(goal)

    def slow(travel):
        def plan(ctl, obs):
            frac = ((ctl.step + 1).double() / travel).clamp(max=1.0)[:, None]
            no = torch.zeros(ctl.n, dtype=torch.bool)
            return ctl.start + frac * (goal - ctl.start), no, no, full(ctl.n, PHASE_POLICY)
        return plan

    late = run_episodes("hybrid", sigma, runs, seed, setup=setup, batch_size=runs, factory=factory_for(slow(20)))
    assert not late.success.any() and np.all(late.end_reason == END_CAP)
    early = run_episodes("hybrid", sigma, runs, seed, setup=setup, batch_size=runs, factory=factory_for(slow(8)))
    assert early.success.all() and np.all((early.hit_phase2 >= 6) & (early.hit_phase2 <= 12))


def test_the_pool_refills_arms_until_every_episode_has_run():
    def plan(ctl, obs):
        done = ctl.step >= 4
        return ctl.start, done, torch.zeros(ctl.n, dtype=torch.bool), full(ctl.n, PHASE_SCAN)

    res = run_episodes("scan", 30.0, 11, 0, setup=setup_with(), batch_size=3, factory=factory_for(plan))
    assert np.all(res.end_reason == END_DONE) and np.all(res.steps == 4)
    assert np.array_equal(res.targets, setup_with().draw_targets(30.0, 11, 0))


def test_a_mode_without_controller_is_named_in_the_error():
    def factory(mode, *args, **kw):
        raise ValueError("mode %r is not implemented yet" % mode)

    with pytest.raises(EvaluationError, match="'drl'"):
        run_episodes("drl", 30.0, 2, 0, setup=setup_with(), batch_size=2, factory=factory)
    with pytest.raises(EvaluationError, match="unknown mode 'ppo'"):
        run_episodes("ppo", 30.0, 2, 0, setup=setup_with(), batch_size=2, factory=factory)


# -- command line ----------------------------------------------------------------------------------

def run_cli(*args):
    env = dict(os.environ, PYTHONPATH=os.path.join(ROOT, "src"))
    return subprocess.run([sys.executable, os.path.join(ROOT, "scripts", "evaluate.py")] + list(args),
                          cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                          universal_newlines=True, timeout=300)


def test_evaluate_script_end_to_end(tmp_path):
    # The real scan controller on 8 seeded episodes, each cut at 40 Phase I steps (the episode
    # cap comes from a copy of config/episodes.yaml) so that the test stays short.
    with open(paths.config_file(protocol.CONFIG_NAME)) as stream:
        data = yaml.safe_load(stream)
    data["success"]["max_phase1_steps"] = 40
    cfg = tmp_path / "episodes.yaml"
    cfg.write_text(yaml.safe_dump(data))
    out = tmp_path / "out"
    proc = run_cli("--mode", "scan", "--sigma-mm", "30", "--runs", "8", "--seed", "3", "--batch-size", "8",
                   "--config", str(cfg), "--out", str(out), "--no-progress")
    assert proc.returncode == 0, proc.stderr
    rows = json.loads((out / "results.json").read_text())
    assert len(rows) == 1
    row = rows[0]
    for key in ("mode", "sigma_mm", "runs", "success_rate", "ci_low", "ci_high", "phase1_steps_mean",
                "phase2_steps_mean", "selfstop_true_rate", "selfstop_false_rate", "noise", "activity_scale",
                "dwell_s", "r_mm", "seed", "wall_s"):
        assert key in row
    assert row["mode"] == "scan" and row["sigma_mm"] == 30.0 and row["runs"] == 8 and row["seed"] == 3
    assert row["noise"] == "paper" and row["max_phase1_steps"] == 40
    assert 0.0 <= row["ci_low"] <= row["success_rate"] <= row["ci_high"] <= 1.0
    table = (out / "results.md").read_text()
    assert "| scan | 30 | 8 |" in table and "0.97" in table  # ours and the paper's
    assert "| scan | 30 | 8 |" in proc.stdout
    lines = (out / "episodes_scan_sigma30.csv").read_text().splitlines()
    assert len(lines) == 9 and all(",cap," in l or ",done," in l for l in lines[1:])


def test_a_bayes_row_states_its_priors_shape(setup):
    """A Bayesian row records the prior's sigma and its mixture's scales, and the table's set-up
    line says which it was: the node's mixture from config/controller.yaml, or one Gaussian of
    the cell's spread when the prior is matched to it (the targets' own law)."""
    from dvrk_radioguide.sim.evaluation import describe_setup
    node = controller_config(None)["bayes_prior"]
    rows = {}
    # the node's prior on a cell as wide as its sigma (70 mm): still not the cell's spread
    for prior, sigma in ((None, node["sigma_mm"]), ("spread", 30.0)):
        rows[prior], _ = evaluation_row("bayes", prior, sigma, setup)
    assert rows[None]["prior_sigma_mm"] == node["sigma_mm"]
    assert rows[None]["prior_sigma_scales"] == [float(v) for v in node["sigma_scales"]]
    assert rows["spread"]["prior_sigma_mm"] == 30.0 and rows["spread"]["prior_sigma_scales"] == [1.0]
    assert "(the cell's spread), one Gaussian of that sd" in describe_setup([rows["spread"]], setup)
    if node["sigma_scales"] != [1.0]:
        text = describe_setup([rows[None]], setup)
        assert "mixture of Gaussians of sd sigma x" in text and "the cell's spread" not in text


def evaluation_row(mode, prior, sigma_mm, setup):
    from dvrk_radioguide.sim.evaluation import evaluate
    return evaluate(mode, sigma_mm, 2, seed=1, noise="poisson", setup=setup, batch_size=2, time_budget_s=0.5,
                    prior_sigma_mm=prior)


@pytest.mark.parametrize("args, message", [
    (["--runs", "0"], "--runs"),
    (["--sigma-mm", "-5"], "--sigma-mm"),
    (["--mode", "ppo"], "--mode"),
    (["--noise", "gauss"], "--noise"),
    (["--dwell-s", "0"], "--dwell-s"),
    (["--activity-scale", "x"], "--activity-scale"),
    (["--sigma-abs", "-1"], "--sigma-abs"),
])
def test_bad_arguments_exit_2(tmp_path, capsys, args, message):
    from dvrk_radioguide.sim import evaluation

    with pytest.raises(SystemExit) as exc:
        evaluation.main(args + ["--out", str(tmp_path / "x"), "--no-progress"])
    assert exc.value.code == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "x").exists()


def test_bad_arguments_exit_2_from_the_script(tmp_path):
    proc = run_cli("--runs", "-3", "--out", str(tmp_path / "x"))
    assert proc.returncode == 2 and "--runs" in proc.stderr


def test_the_bayesian_prior_can_be_matched_to_the_cell_and_the_paper_modes_have_none():
    """--prior-sigma-mm: 'spread' gives the Bayesian modes a prior whose sd is the cell's target
    spread (every other setting of config/controller.yaml kept), 'config' the node's, a number that
    number; the paper's modes take config/controller.yaml as it is, so they stay reproducible."""
    base = controller_config(None)
    assert controller_config_for("hybrid", 30.0) is None and controller_config_for("bayes", None) is None
    cfg = controller_config_for("bayes", 30.0)
    # one Gaussian of that sd, whatever mixture the node's prior is
    assert cfg["bayes_prior"]["sigma_mm"] == 30.0 and cfg["bayes_prior"]["sigma_scales"] == [1.0]
    assert {k: v for k, v in cfg["bayes_prior"].items() if k not in ("sigma_mm", "sigma_scales")} == \
        {k: v for k, v in base["bayes_prior"].items() if k not in ("sigma_mm", "sigma_scales")}
    assert cfg["bayes_posterior"] == base["bayes_posterior"]
    assert controller_config(None)["bayes_prior"]["sigma_mm"] == base["bayes_prior"]["sigma_mm"]  # not mutated
    parser = build_parser()
    assert parser.parse_args([]).prior_sigma_mm is None     # the node's prior, config/controller.yaml's
    assert parser.parse_args(["--prior-sigma-mm", "spread"]).prior_sigma_mm == "spread"
    assert parser.parse_args(["--prior-sigma-mm", "config"]).prior_sigma_mm is None
    assert parser.parse_args(["--prior-sigma-mm", "40"]).prior_sigma_mm == 40.0
    for bad in ("0", "wide"):
        with pytest.raises(SystemExit):
            parser.parse_args(["--prior-sigma-mm", bad])
