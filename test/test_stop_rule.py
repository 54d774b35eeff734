"""The stop rule: "localised" from observations only, checked against known sources."""
import math

import pytest
import torch

from dvrk_radioguide.control.angle_module import ANGLE_MODULE_SCHEMA, AngleEstimate, AngleModule
from dvrk_radioguide.config import validate_section
from dvrk_radioguide.probe.counting_noise import NoiseModel
from dvrk_radioguide.probe.probe_model import ProbeParams, expected_cps
from dvrk_radioguide.control.scanner import blur_matrix, gaussian_blur, implied_distance_mm, rot_x, rot_y
from dvrk_radioguide.control.stop_rule import STOP_RULE_SCHEMA, StopRule

F64 = torch.float64


@pytest.fixture(autouse=True, scope="module")
def one_thread():
    """Speed only (see test_angle_module.py); restored afterwards."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def approach_histories(final_mm, seed, jitter_deg=15.0):
    """Three Phase-I-like rounds (5 x 5 axis grids, alpha 30, 24, 19.2 deg) per arm, from tips
    at 4, 2 and 1 times the arm's final distance ``final_mm`` (n,) from its source, each round's
    centre axis jittered ~15 deg off the source. Returns source, tips, axes (m)."""
    n = final_mm.shape[0]
    g = torch.Generator().manual_seed(seed)
    src = torch.randn(n, 3, generator=g, dtype=F64) * 0.02
    away = torch.randn(n, 3, generator=g, dtype=F64)
    away = away / away.norm(dim=-1, keepdim=True)
    x = torch.linalg.cross(-away, torch.tensor([0.3, 0.5, 0.8], dtype=F64).expand(n, 3))
    x = x / x.norm(dim=-1, keepdim=True)
    frame = torch.stack([x, torch.linalg.cross(-away, x), -away], -1)
    u = torch.linspace(-1.0, 1.0, 5, dtype=F64)
    pu, yu = [a.flatten() for a in torch.meshgrid(u, u, indexing="ij")]
    tips, axes = [], []
    for i, factor in enumerate((4.0, 2.0, 1.0)):
        off = torch.randn(n, 2, generator=g, dtype=F64) * math.radians(jitter_deg)
        centre = torch.matmul(frame, torch.matmul(rot_x(off[:, 0]), rot_y(off[:, 1])))
        alpha = math.radians(30.0) * 0.8 ** i
        grid = torch.matmul(centre[:, None], torch.matmul(rot_x(alpha * pu), rot_y(alpha * yu)))
        tips.append((src + 1e-3 * factor * final_mm[:, None] * away)[:, None].expand(n, 25, 3))
        axes.append(grid[..., 2])
    return src, torch.cat(tips, 1), torch.cat(axes, 1)


def declare(noise_kind, true_activity, believed_activity, n=512, seed=1):
    """Run the angle module and the stop rule as the scan mode does at a round's end: start
    from the last round's blurred peak, level = that peak. Returns (declared, true distance mm)."""
    g = torch.Generator().manual_seed(seed + 100)
    final = 0.5 + 14.5 * torch.rand(n, generator=g, dtype=F64)
    src, tips, axes = approach_histories(final, seed)
    noise = NoiseModel(noise_kind)
    rate = expected_cps(tips, axes, src[:, None], ProbeParams(activity_scale=true_activity))
    cps = noise.sample(rate, torch.Generator().manual_seed(seed + 200))[0]
    believed = ProbeParams(activity_scale=believed_activity)
    am = AngleModule(believed, noise, validate_section({}, ANGLE_MODULE_SCHEMA, "angle_module"))
    rule = StopRule(believed, validate_section({}, STOP_RULE_SCHEMA, "stop_rule"))
    last = cps[:, -25:]
    level, peak = gaussian_blur(last, torch.ones_like(last, dtype=torch.bool), blur_matrix(5, 1.0)).max(-1)
    peak_axis = axes[:, -25:][torch.arange(n), peak]
    start = am.initial_guess(tips[:, -1], peak_axis, implied_distance_mm(level, believed))
    est = am.fit(tips, axes, cps, torch.ones_like(cps, dtype=torch.bool), start, tips[:, -1], peak_axis)
    return rule.decide(est, level), final


@pytest.mark.parametrize("noise_kind, true_activity, believed_activity, min_near_declared", [
    ("paper", 1.0, 1.0, 0.8),      # the paper's set-up
    ("paper", 0.5, 1.0, 0.8),      # the source half as active as believed
    ("paper", 2.0, 1.0, 0.8),      # twice as active
    ("poisson", 20.0, 20.0, 0.4),  # counting statistics, 0.1 s dwell, a strong source
])
def test_false_positives_are_rare_and_close_sources_are_declared(noise_kind, true_activity, believed_activity,
                                                                min_near_declared):
    """512 seeded arms, final tip-source distance uniform in [0.5, 15] mm. Bounds: at most 1 % of
    the declared arms truly farther than 5 mm (none were, in development, for these and four
    other Poisson seeds), and at least 80 % ('paper' noise; 92 % seen) or 40 % (Poisson; 51-62 %
    seen) of the arms truly within 2 mm declared (the rest are left to the next round)."""
    declared, true_mm = declare(noise_kind, true_activity, believed_activity)
    false_pos = declared & (true_mm > 5.0)
    assert int(declared.sum()) >= 30
    assert float(false_pos.sum()) <= 0.01 * float(declared.sum())
    near = true_mm <= 2.0
    assert float(declared[near].float().mean()) >= min_near_declared
    # and nothing is declared from far away
    assert not bool((declared & (true_mm > 8.0)).any())


def test_faint_sources_are_not_declared():
    """Poisson counting at the paper's calibration activity: the level test keeps quiet."""
    declared, true_mm = declare("poisson", 1.0, 1.0, n=256, seed=2)
    assert not bool((declared & (true_mm > 5.0)).any())


def estimate(**kw):
    base = dict(source=torch.zeros(1, 3, dtype=F64), activity=torch.ones(1, dtype=F64),
                cov_mm2=torch.eye(3, dtype=F64)[None] * 0.1, sigma_mm=torch.tensor([0.5], dtype=F64),
                angle_rad=torch.zeros(1, dtype=F64), distance_mm=torch.tensor([2.0], dtype=F64),
                chi2=torch.ones(1, dtype=F64), n_used=torch.tensor([75]), ok=torch.tensor([True]))
    base.update({k: torch.as_tensor(v).reshape(1) for k, v in kw.items()})
    return AngleEstimate(**base)


def test_each_condition_is_needed():
    params = ProbeParams()
    rule = StopRule(params, validate_section({}, STOP_RULE_SCHEMA, "stop_rule"))
    level = rule.predicted_level(estimate())  # the model's on-axis rate at 2 mm, ~46 cps
    assert 40.0 < float(level[0]) < 60.0
    assert bool(rule.decide(estimate(), level)[0])
    assert not bool(rule.decide(estimate(ok=False), level)[0])
    assert not bool(rule.decide(estimate(distance_mm=3.5), level)[0])
    assert not bool(rule.decide(estimate(sigma_mm=2.0), level)[0])
    assert not bool(rule.decide(estimate(sigma_mm=float("inf")), level)[0])
    side = estimate(angle_rad=math.radians(40.0))  # close, but off to the side
    assert not bool(rule.decide(side, rule.predicted_level(side))[0])
    ahead = estimate(angle_rad=math.radians(25.0))  # the level test then uses the model at 25 deg
    assert float(rule.predicted_level(ahead)[0]) < float(level[0])
    assert bool(rule.decide(ahead, rule.predicted_level(ahead))[0])
    assert not bool(rule.decide(estimate(), 0.4 * level)[0])  # reading too low for a source that close
    assert bool(rule.decide(estimate(), 0.6 * level)[0])
    assert not bool(rule.decide(estimate(), torch.tensor([float("nan")], dtype=F64))[0])
    dim = estimate(activity=0.01)  # a faint source predicts ~0.7 cps: min_cps decides
    assert not bool(rule.decide(dim, torch.tensor([1.5], dtype=F64))[0])
