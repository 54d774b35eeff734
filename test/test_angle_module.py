"""Angle Prediction Module: batched fit of the source position and activity to probe histories."""
import math

import pytest
import torch

from dvrk_radioguide.control.angle_module import ANGLE_MODULE_SCHEMA, AngleModule, AngleModuleError
from dvrk_radioguide.config import validate_section
from dvrk_radioguide.probe.counting_noise import NoiseModel
from dvrk_radioguide.probe.probe_model import ProbeParams, detection_geometry, expected_cps
from dvrk_radioguide.control.scanner import rot_x, rot_y

F64 = torch.float64


@pytest.fixture(autouse=True, scope="module")
def one_thread():
    """Speed only: on the shared 2-core test machine, torch's intra-op threads on these
    mid-sized tensors are many times slower than one thread. Restored afterwards."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def module(noise="none", params=None, **kw):
    return AngleModule(params or ProbeParams(), NoiseModel(noise), validate_section(kw, ANGLE_MODULE_SCHEMA, "am"))


def scan_histories(n, seed, distances=(40.0, 25.0, 12.0), jitter_deg=15.0):
    """Histories shaped like Phase I's: rounds of 5 x 5 axis grids (alpha 30, 24, 19.2 deg) from
    tips approaching a source along a random direction, each round's centre axis up to ~15 deg
    off the source. Returns source (n, 3) m, tips (n, H, 3), axes (n, H, 3)."""
    g = torch.Generator().manual_seed(seed)
    src = torch.randn(n, 3, generator=g, dtype=F64) * 0.02
    away = torch.randn(n, 3, generator=g, dtype=F64)
    away = away / away.norm(dim=-1, keepdim=True)
    z = -away
    x = torch.linalg.cross(z, torch.tensor([0.3, 0.5, 0.8], dtype=F64).expand(n, 3))
    x = x / x.norm(dim=-1, keepdim=True)
    frame = torch.stack([x, torch.linalg.cross(z, x), z], -1)
    u = torch.linspace(-1.0, 1.0, 5, dtype=F64)
    pu, yu = [a.flatten() for a in torch.meshgrid(u, u, indexing="ij")]
    tips, axes = [], []
    for i, d in enumerate(distances):
        off = torch.randn(n, 2, generator=g, dtype=F64) * math.radians(jitter_deg)
        centre = torch.matmul(frame, torch.matmul(rot_x(off[:, 0]), rot_y(off[:, 1])))
        alpha = math.radians(30.0) * 0.8 ** i
        grid = torch.matmul(centre[:, None], torch.matmul(rot_x(alpha * pu), rot_y(alpha * yu)))
        tips.append((src + 1e-3 * d * away)[:, None].expand(n, 25, 3))
        axes.append(grid[..., 2])
    return src, torch.cat(tips, 1), torch.cat(axes, 1)


def readings(src, tips, axes, noise, params=None, seed=7):
    rate = expected_cps(tips, axes, src[:, None], params or ProbeParams())
    return NoiseModel(noise).sample(rate, torch.Generator().manual_seed(seed))[0]


def phase_one_start(tips, axes):
    """The start Phase I would give: 15 mm along the last round's centre axis."""
    return tips[:, -1] + 0.015 * axes[:, -13]


def fit(am, src, tips, axes, cps, valid=None, start=None):
    valid = torch.ones_like(cps, dtype=torch.bool) if valid is None else valid
    start = phase_one_start(tips, axes) if start is None else start
    return am.fit(tips, axes, cps, valid, start, tips[:, -1], axes[:, -13])


def test_jacobian_matches_central_differences_of_the_model():
    am = module()
    src, tips, axes = scan_histories(8, seed=1)
    p_mm = src * 1e3 + torch.tensor([1.0, -2.0, 0.5], dtype=F64)
    s = torch.full((8,), 1.7, dtype=F64)
    unit = axes / axes.norm(dim=-1, keepdim=True)
    rate, jac = am._linearise(p_mm, s, tips, axes, unit)
    assert torch.allclose(rate, expected_cps(tips, axes, (p_mm * 1e-3)[:, None], am.unit))
    h = 1e-4
    num = []
    for k in range(3):
        e = torch.zeros(3, dtype=F64)
        e[k] = h
        plus = expected_cps(tips, axes, ((p_mm + e) * 1e-3)[:, None], am.unit)
        minus = expected_cps(tips, axes, ((p_mm - e) * 1e-3)[:, None], am.unit)
        num.append(s[:, None] * (plus - minus) / (2 * h))
    num = torch.stack(num, -1)
    # away from the cone's kink in f(alpha), where the derivative jumps
    _, alpha = detection_geometry(tips, axes, (p_mm * 1e-3)[:, None])
    smooth = (alpha - ProbeParams().threshold_rad).abs() > math.radians(0.5)
    assert bool(smooth.float().mean() > 0.5)
    scale = num.abs().amax(-1, keepdim=True).clamp_min(1e-6)
    err = ((jac[..., :3] - num).abs() / scale)[smooth]
    assert float(err.max()) < 1e-4
    assert torch.allclose(jac[..., 3], rate)


def test_recovers_the_source_from_noiseless_histories():
    am = module("none")
    src, tips, axes = scan_histories(64, seed=2)
    params = ProbeParams(activity_scale=1.0)
    est = fit(am, src, tips, axes, readings(src, tips, axes, "none", params))
    err_mm = (est.source - src).norm(dim=-1) * 1e3
    assert float(err_mm.max()) < 1.0
    assert float(err_mm.median()) < 1e-3
    assert bool(est.ok.all())
    assert float((est.activity - 1.0).abs().median()) < 1e-4


def test_recovers_the_source_with_the_papers_noise():
    """'paper' noise (Gaussian 0.05 cps + 2 % of the rate): with tips at 40, 25 and 12 mm, the
    median error is under 0.3 mm and 95 % of 256 arms are within 1 mm."""
    am = module("paper")
    src, tips, axes = scan_histories(256, seed=3)
    est = fit(am, src, tips, axes, readings(src, tips, axes, "paper", seed=11))
    err_mm = (est.source - src).norm(dim=-1) * 1e3
    assert float(err_mm.median()) < 0.3
    assert float((err_mm < 1.0).float().mean()) >= 0.95
    assert float(est.ok.float().mean()) >= 0.95
    # the reported uncertainty means something: most errors are within 3 sigma
    assert float((err_mm <= 3.0 * est.sigma_mm).float().mean()) >= 0.8
    assert torch.isfinite(est.source).all() and torch.isfinite(est.angle_rad).all()


def test_angle_and_distance_are_from_the_current_pose():
    am = module("none")
    src, tips, axes = scan_histories(16, seed=4)
    est = fit(am, src, tips, axes, readings(src, tips, axes, "none"))
    d, a = detection_geometry(tips[:, -1], axes[:, -13], est.source)
    assert torch.allclose(est.distance_mm, d) and torch.allclose(est.angle_rad, a)
    d_true, a_true = detection_geometry(tips[:, -1], axes[:, -13], src)
    assert torch.allclose(est.distance_mm, d_true, atol=1.0)
    assert torch.allclose(est.angle_rad, a_true, atol=math.radians(5.0))


def test_batch_rows_do_not_interact():
    am = module("paper")
    src, tips, axes = scan_histories(6, seed=5)
    cps = readings(src, tips, axes, "paper")
    whole = fit(am, src, tips, axes, cps)
    for i in (0, 3, 5):
        one = fit(am, src[i:i + 1], tips[i:i + 1], axes[i:i + 1], cps[i:i + 1])
        assert torch.allclose(one.source[0], whole.source[i], atol=1e-12)
        assert torch.allclose(one.sigma_mm[0], whole.sigma_mm[i])


def test_several_starts_take_the_lowest_cost():
    am = module("none")
    src, tips, axes = scan_histories(8, seed=6)
    cps = readings(src, tips, axes, "none")
    bad = tips[:, -1] - 0.03 * axes[:, -13]  # behind the probe
    good = phase_one_start(tips, axes)
    both = fit(am, src, tips, axes, cps, start=torch.stack([bad, good], 1))
    assert float(((both.source - src).norm(dim=-1) * 1e3).max()) < 1.0


def test_empty_and_non_finite_histories_are_flagged_not_nan():
    am = module("paper")
    src, tips, axes = scan_histories(4, seed=8)
    cps = readings(src, tips, axes, "paper")
    valid = torch.ones_like(cps, dtype=torch.bool)
    valid[0] = False  # arm 0: empty history
    valid[1, 5:] = False  # arm 1: 5 samples, fewer than min_samples
    cps_bad = cps.clone()
    cps_bad[2, ::3] = float("nan")  # arm 2: a third of the readings NaN
    tips_bad = tips.clone()
    tips_bad[3, 4] = float("inf")  # arm 3: one pose not finite
    est = fit(am, src, tips_bad, axes, cps_bad, valid)
    for field in est:
        assert not torch.isnan(field.float()).any()
    assert est.ok.tolist()[:2] == [False, False]
    assert math.isinf(float(est.sigma_mm[0])) and math.isinf(float(est.sigma_mm[1]))
    start = phase_one_start(tips, axes)
    assert torch.equal(est.source[0], start[0])
    assert est.n_used.tolist() == [0, 5, 75 - 25, 74]
    # NaN samples are simply left out: same result as marking them invalid
    keep = torch.isfinite(cps_bad[2:3])
    ref = fit(am, src[2:3], tips[2:3], axes[2:3], torch.nan_to_num(cps_bad[2:3]), keep)
    assert torch.allclose(est.source[2], ref.source[0], atol=1e-12)
    assert bool(est.ok[2]) and bool(est.ok[3])


def test_bad_arguments_raise():
    am = module()
    src, tips, axes = scan_histories(2, seed=9)
    cps = readings(src, tips, axes, "none")
    valid = torch.ones_like(cps, dtype=torch.bool)
    start = phase_one_start(tips, axes)
    with pytest.raises(AngleModuleError, match="starts must be finite"):
        am.fit(tips, axes, cps, valid, start * float("nan"), tips[:, -1], axes[:, -1])
    with pytest.raises(AngleModuleError, match="cps must have shape"):
        am.fit(tips, axes, cps[:, :10], valid, start, tips[:, -1], axes[:, -1])
    with pytest.raises(AngleModuleError, match="tips must have shape"):
        am.fit(tips[0], axes, cps, valid, start, tips[:, -1], axes[:, -1])
    with pytest.raises(AngleModuleError, match="zero length"):
        am.fit(tips, axes, cps, valid, start, tips[:, -1], axes[:, -1] * 0.0)


def test_data_the_model_cannot_explain_is_flagged():
    am = module("paper")
    src, tips, axes = scan_histories(8, seed=10)
    g = torch.Generator().manual_seed(3)
    junk = torch.rand(tips.shape[:2], generator=g, dtype=F64) * 50.0
    est = fit(am, src, tips, axes, junk)
    assert not bool(est.ok.any())
    assert bool((est.chi2 > am.cfg["chi2_max"]).all())
