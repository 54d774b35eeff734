"""control/posterior_check.py and scripts/check_posterior.py: the particle posterior against
importance sampling from the prior."""
import importlib.util
import json
import math
import os

import pytest
import torch

from dvrk_radioguide.control.controller import Observation
from dvrk_radioguide.control.modes import make_controller
from dvrk_radioguide.control.posterior_check import compare, importance_draws
from dvrk_radioguide.sim import episodes
from dvrk_radioguide.sim.simulator import default_kinematics

torch.set_num_threads(1)
ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
KIN = default_kinematics(torch.float64, "cpu")
SETUP = episodes.EpisodeSetup.from_config()


def _controller():
    setting = SETUP.noise_setting("poisson")
    ctl = make_controller("bayes", 1, KIN, setting.params, setting.noise)
    q0 = torch.as_tensor(SETUP.start_q).reshape(1, 6)
    tip, axis = KIN.probe_tip_axis(q0)
    nan = torch.tensor([float("nan")], dtype=torch.float64)
    ctl.reset(Observation(q0, torch.zeros_like(q0), tip, axis, nan, nan.clone(), torch.zeros(1, dtype=torch.long),
                          None, None))
    return ctl.inner.posterior, tip, axis


def test_before_any_reading_both_are_the_prior():
    post, tip, axis = _controller()
    mean = post.prior_mean[0]
    out = compare(post, 0, mean, radii_mm=(40.0, 80.0), draws=16384, seed=1)
    # every draw inside the truncation weighs the same: the ESS is the kept share of the draws
    assert 0.3 * 16384 < out["ess"] <= 16384
    for r in (40.0, 80.0):
        assert out["is_within_%g" % r] == pytest.approx(out["pf_within_%g" % r], abs=0.08)
    # the log-uniform activity on [0.1, 20]: mean (20 - 0.1) / ln(200) = 3.76
    expected = (math.exp(post.u_hi) - math.exp(post.u_lo)) / (post.u_hi - post.u_lo)
    assert out["is_activity"] == pytest.approx(expected, rel=0.05)
    assert out["pf_activity"] == pytest.approx(expected, rel=0.25)
    # with no reading the exact posterior's shares are the prior's
    assert out["is_shells"] == pytest.approx(out["prior_shells"], abs=1e-9) and sum(out["is_shells"]) == pytest.approx(1.0)
    lo, mid, hi = out["prior_activity"]
    span = post.u_hi - post.u_lo
    assert lo == pytest.approx((math.log(0.3) - post.u_lo) / span, abs=0.02)
    assert hi == pytest.approx((post.u_hi - math.log(3.0)) / span, abs=0.02)


def test_after_readings_the_particles_hold_the_exact_posterior_s_mass():
    """Readings from a source 25 mm along the start axis at 4x activity: counts far above the
    background narrow the posterior to a cone about the axis. The particles' mass within 20 mm
    of the source must agree with importance sampling's (which needs no filter at all)."""
    post, tip, axis = _controller()
    source = 1e3 * tip[0] + 25.0 * axis[0]
    theta = torch.cat([source, torch.tensor([math.log(4.0)], dtype=torch.float64)])[None, None]
    lam = float(post.rate(theta, 1e3 * tip[:, None], axis[:, None]))
    gen = torch.Generator().manual_seed(5)
    for _ in range(10):
        counts = torch.poisson(torch.tensor([lam * 0.1], dtype=torch.float64), generator=gen)
        post.update(tip, axis, counts / 0.1, counts=counts, dwell_s=torch.tensor([0.1], dtype=torch.float64))
    _, w, inside = importance_draws(post, 0, draws=65536, seed=2)
    assert bool((w[~inside] == 0).all())
    out = compare(post, 0, source, radii_mm=(20.0,), draws=65536, seed=2, activity=4.0)
    assert out["ess"] == pytest.approx(float(1.0 / (w * w).sum())) and out["ess"] > 200.0  # enough to compare with
    assert out["is_within_20"] > 0.1  # the readings moved mass towards the source (the prior holds about 0.01)
    assert out["pf_within_20"] == pytest.approx(out["is_within_20"], abs=0.12)
    # counts far above the background: weak sources are ruled out, strong ones gain
    assert out["is_activity_bins"][0] < 0.5 * out["prior_activity"][0]
    assert out["is_activity_bins"][2] > out["prior_activity"][2]
    # the true source is a likely one: its log density within a few nats of the particles' median
    assert abs(out["logpost_point"] - out["pf_logpost_median"]) < 5.0


def _script():
    spec = importlib.util.spec_from_file_location("check_posterior", os.path.join(ROOT, "scripts", "check_posterior.py"))
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_the_script_prints_one_line_per_arm_and_time(capsys):
    assert _script().main(["--sigma-mm", "30", "--runs", "2", "--seed", "1", "--at-s", "0.5,1",
                           "--draws", "2048"]) == 0
    lines = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    checks = [line for line in lines if "arm" in line]
    assert [(c["t_s"], c["arm"]) for c in checks] == [(0.5, 0), (0.5, 1), (1.0, 0), (1.0, 1)]
    assert all(0.0 <= c["is_within_10"] <= c["is_within_20"] <= 1.0 and c["ess"] > 1.0 for c in checks)
    assert lines[-1]["success"] == [False, False]  # 1 s is too short to reach a source


@pytest.mark.parametrize("argv, what", [(["--at-s", "0"], "--at-s"), (["--arms", "a"], "--arms"),
                                         (["--draws", "0"], "--draws")])
def test_bad_arguments_exit_2(argv, what, capsys):
    with pytest.raises(SystemExit) as exc:
        _script().main(argv)
    assert exc.value.code == 2 and what in capsys.readouterr().err


def test_an_arm_beyond_the_episodes_exits_2(capsys):
    assert _script().main(["--runs", "2", "--arms", "3", "--at-s", "0.5", "--draws", "64"]) == 2
    assert "arm 3" in capsys.readouterr().err
