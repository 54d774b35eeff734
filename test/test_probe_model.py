"""The Corrected Solid Angle Model: values, edge cases, numpy/torch agreement, config."""
import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from dvrk_radioguide.config import ConfigError
from dvrk_radioguide.probe.probe_model import (
    ProbeModelError,
    ProbeParams,
    angle_factor,
    detection_geometry,
    expected_cps,
    expected_cps_dist_angle,
    load_probe_config,
)

PAPER = ProbeParams()

# On-axis rates from the project's signal budget note (rounded there to 3 figures).
BUDGET = {
    3.0: [59.7, 12.7, 3.95, 1.25, 0.72, 0.45, 0.37, 0.33],
    5.0: [70.1, 25.7, 9.46, 2.88, 1.47, 0.72, 0.51, 0.40],
    7.0: [74.9, 36.7, 16.0, 5.17, 2.56, 1.13, 0.72, 0.50],
}
BUDGET_D = [1.0, 5.0, 10.0, 20.0, 30.0, 50.0, 70.0, 100.0]


def test_defaults_are_the_papers_fit():
    assert (PAPER.l_mm, PAPER.c1, PAPER.c2) == (26.5, 173.78, 0.29)
    assert PAPER.r_mm == 5.0 and PAPER.activity_scale == 1.0 and PAPER.background_scale == 1.0


@pytest.mark.parametrize("r_mm", sorted(BUDGET))
def test_on_axis_values_match_the_signal_budget(r_mm):
    got = expected_cps_dist_angle(np.array(BUDGET_D), 0.0, PAPER.replace(r_mm=r_mm))
    np.testing.assert_allclose(got, BUDGET[r_mm], rtol=0.006, atol=0.006)


def test_integer_and_list_inputs_are_taken_as_float():
    assert float(expected_cps_dist_angle(10, 0, PAPER)) == pytest.approx(float(expected_cps_dist_angle(10.0, 0.0, PAPER)))
    d, alpha = detection_geometry([0, 0, 0], [0, 0, 1], [[0, 0, 1], [1, 0, 0]])
    np.testing.assert_allclose(d, [1000.0, 1000.0])
    np.testing.assert_allclose(alpha, [0.0, math.pi / 2])


def test_formula_against_a_direct_evaluation_of_eq1():
    d, alpha = 12.0, math.radians(35.0)
    p = PAPER.replace(activity_scale=2.5, background_scale=0.5)
    f = 2 * p.r_mm / (p.l_mm * math.tan(alpha))
    assert alpha > math.atan(2 * p.r_mm / p.l_mm)
    direct = 2.5 * p.c1 * 0.5 * (1 - 1 / math.sqrt(p.r_mm ** 2 / d ** 2 + 1)) * f + 0.5 * p.c2
    assert expected_cps_dist_angle(d, alpha, p) == pytest.approx(direct, rel=1e-12)


def test_f_is_one_inside_the_cone_and_continuous_at_its_edge():
    edge = math.atan(2 * PAPER.r_mm / PAPER.l_mm)
    assert PAPER.threshold_rad == pytest.approx(edge)
    inside = np.linspace(0.0, edge, 50)
    np.testing.assert_array_equal(angle_factor(inside, PAPER), 1.0)
    eps = 1e-9
    assert float(angle_factor(edge + eps, PAPER)) == pytest.approx(1.0, abs=1e-7)
    assert float(angle_factor(edge - eps, PAPER)) == 1.0
    # and it falls monotonically to 0 at 90 degrees
    outside = np.linspace(edge, math.pi / 2, 200)
    f = angle_factor(outside, PAPER)
    assert np.all(np.diff(f) <= 1e-15)
    assert float(angle_factor(math.pi / 2 - 1e-9, PAPER)) < 1e-8


@pytest.mark.parametrize("alpha", [math.pi / 2, 1.6, 2.5, math.pi])
def test_source_behind_the_face_gives_background_only(alpha):
    p = PAPER.replace(background_scale=3.0)
    assert float(expected_cps_dist_angle(10.0, alpha, p)) == pytest.approx(3.0 * p.c2, abs=0.0)


def test_distance_zero_is_the_contact_rate_and_continuous():
    contact = PAPER.c1 / 2 + PAPER.c2
    assert float(expected_cps_dist_angle(0.0, 0.0, PAPER)) == pytest.approx(contact, rel=1e-15)
    assert PAPER.contact_cps == pytest.approx(contact)
    near = expected_cps_dist_angle(np.array([1e-12, 1e-9, 1e-6]), 0.0, PAPER)
    np.testing.assert_allclose(near, contact, rtol=1e-6)


def test_falls_with_distance_and_angle():
    d = np.linspace(0.0, 200.0, 400)
    a = expected_cps_dist_angle(d, 0.0, PAPER)
    assert np.all(np.diff(a) < 0)
    alpha = np.linspace(0.0, math.pi / 2, 400)
    b = expected_cps_dist_angle(20.0, alpha, PAPER)
    assert np.all(np.diff(b) <= 0) and b[0] > b[-1]


def test_scales_act_on_their_own_terms():
    base = float(expected_cps_dist_angle(15.0, 0.2, PAPER))
    double = float(expected_cps_dist_angle(15.0, 0.2, PAPER.replace(activity_scale=2.0)))
    assert double - PAPER.c2 == pytest.approx(2 * (base - PAPER.c2))
    no_bg = float(expected_cps_dist_angle(15.0, 0.2, PAPER.replace(background_scale=0.0)))
    assert base - no_bg == pytest.approx(PAPER.c2)


def test_large_distance_keeps_float32_non_negative_and_finite():
    d = np.array([1e3, 1e6, 1e20, 1e30], dtype=np.float32)
    a = expected_cps_dist_angle(d, np.zeros(4, dtype=np.float32), PAPER)
    assert a.dtype == np.float32
    assert np.all(np.isfinite(a)) and np.all(a >= PAPER.c2 * (1 - 1e-6))


@settings(max_examples=300, deadline=None)
@given(d=st.floats(0.0, 1e12), alpha=st.floats(-20.0, 20.0),
       r=st.floats(0.01, 50.0), l=st.floats(0.01, 500.0))
def test_never_negative_or_nan_for_finite_input(d, alpha, r, l):
    p = PAPER.replace(r_mm=r, l_mm=l)
    a = float(expected_cps_dist_angle(d, alpha, p))
    assert math.isfinite(a)
    assert p.c2 - 1e-12 <= a <= p.contact_cps + 1e-9
    # the angle is unsigned
    assert a == float(expected_cps_dist_angle(d, -alpha, p))


def test_bad_inputs_are_rejected():
    with pytest.raises(ProbeModelError, match="distance must be >= 0"):
        expected_cps_dist_angle(np.array([1.0, -1.0]), 0.0, PAPER)
    with pytest.raises(ProbeModelError, match="finite"):
        expected_cps_dist_angle(np.array([1.0, np.nan]), 0.0, PAPER)
    with pytest.raises(ProbeModelError, match="finite"):
        expected_cps_dist_angle(1.0, float("inf"), PAPER)
    with pytest.raises(ProbeModelError, match="zero length"):
        detection_geometry(np.zeros(3), np.zeros(3), np.ones(3))
    with pytest.raises(ProbeModelError, match=r"shape \(\.\.\., 3\)"):
        detection_geometry(np.zeros(2), np.ones(2), np.ones(2))
    with pytest.raises(ProbeModelError, match="finite"):
        detection_geometry(np.zeros(3), np.array([0, 0, np.nan]), np.ones(3))


# ----------------------------------------------------------------------------- geometry


def test_geometry_of_known_configurations():
    tip = np.array([0.1, -0.2, 0.05])
    axis = np.array([0.0, 0.0, -3.0])  # not unit: normalised inside
    sources = tip + np.array([
        [0.0, 0.0, -0.03],   # straight ahead, 30 mm
        [0.02, 0.0, 0.0],    # to the side, 20 mm
        [0.0, 0.0, 0.01],    # behind, 10 mm
        [0.01, 0.0, -0.01],  # 45 degrees
        [0.0, 0.0, 0.0],     # on the tip
    ])
    d, alpha = detection_geometry(tip, axis, sources)
    np.testing.assert_allclose(d, [30.0, 20.0, 10.0, math.sqrt(200.0), 0.0], atol=1e-9)
    np.testing.assert_allclose(alpha, [0.0, math.pi / 2, math.pi, math.pi / 4, 0.0], atol=1e-9)
    a = expected_cps(tip, axis, sources, PAPER)
    assert a[1] == PAPER.c2 and a[2] == PAPER.c2
    assert a[4] == pytest.approx(PAPER.contact_cps)
    np.testing.assert_allclose(a[0], expected_cps_dist_angle(30.0, 0.0, PAPER))


def test_axis_length_does_not_matter():
    rng = np.random.default_rng(3)
    tip, axis, src = rng.normal(size=(3, 100, 3)) * 0.05
    scale = rng.uniform(0.01, 100.0, size=(100, 1))
    np.testing.assert_allclose(expected_cps(tip, axis * scale, src, PAPER),
                               expected_cps(tip, axis, src, PAPER), rtol=1e-12)


def test_broadcasting_and_batch_shape():
    rng = np.random.default_rng(4)
    tip = rng.normal(size=(2, 1, 3)) * 0.05
    axis = np.array([0.0, 0.0, 1.0])
    src = rng.normal(size=(4, 5, 3)) * 0.05
    a = expected_cps(tip[:, :, None, :], axis, src, PAPER)
    assert a.shape == (2, 4, 5)
    for i in range(2):
        for j in range(4):
            for k in range(5):
                assert a[i, j, k] == pytest.approx(float(expected_cps(tip[i, 0], axis, src[j, k], PAPER)), rel=1e-12)


# ----------------------------------------------------------------------------- torch


def _random_poses(n, seed):
    rng = np.random.default_rng(seed)
    return rng.normal(size=(n, 3)) * 0.04, rng.normal(size=(n, 3)), rng.normal(size=(n, 3)) * 0.04


def test_torch_float64_equals_numpy():
    tip, axis, src = _random_poses(1000, 5)
    want = expected_cps(tip, axis, src, PAPER)
    got = expected_cps(torch.tensor(tip), torch.tensor(axis), torch.tensor(src), PAPER)
    assert isinstance(got, torch.Tensor) and got.dtype == torch.float64
    np.testing.assert_allclose(got.numpy(), want, rtol=1e-12, atol=1e-12)
    d, alpha = detection_geometry(tip, axis, src)
    got2 = expected_cps_dist_angle(torch.tensor(d), torch.tensor(alpha), PAPER)
    np.testing.assert_allclose(got2.numpy(), expected_cps_dist_angle(d, alpha, PAPER), rtol=1e-12)


def test_torch_float32_keeps_dtype_and_batch_shape():
    tip, axis, src = (torch.tensor(a, dtype=torch.float32).reshape(10, 10, 3) for a in _random_poses(100, 6))
    got = expected_cps(tip, axis, src, PAPER)
    assert got.dtype == torch.float32 and got.shape == (10, 10)
    want = expected_cps(tip.double().numpy(), axis.double().numpy(), src.double().numpy(), PAPER)
    np.testing.assert_allclose(got.numpy(), want, rtol=2e-4, atol=2e-5)


def test_torch_edge_cases_match_numpy():
    d = torch.tensor([0.0, 0.0, 5.0, 5.0, 5.0, 1e30], dtype=torch.float32)
    alpha = torch.tensor([0.0, 3.0, math.pi / 2, PAPER.threshold_rad, -0.3, 0.0], dtype=torch.float32)
    got = expected_cps_dist_angle(d, alpha, PAPER)
    want = expected_cps_dist_angle(d.numpy(), alpha.numpy(), PAPER)
    assert torch.all(torch.isfinite(got)) and torch.all(got >= 0)
    np.testing.assert_allclose(got.numpy(), want, rtol=1e-6)
    d0, a0 = detection_geometry(torch.zeros(3), torch.tensor([0.0, 0.0, 1.0]), torch.zeros(3))
    assert float(d0) == 0.0 and float(a0) == 0.0


def test_torch_mixed_with_numpy_inputs():
    tip, axis, src = _random_poses(20, 7)
    got = expected_cps(tip, torch.tensor(axis, dtype=torch.float32), src, PAPER)
    assert isinstance(got, torch.Tensor) and got.dtype == torch.float32
    np.testing.assert_allclose(got.numpy(), expected_cps(tip, axis, src, PAPER), rtol=2e-4, atol=2e-5)


def test_torch_rejects_bad_input_when_validating():
    with pytest.raises(ProbeModelError):
        expected_cps_dist_angle(torch.tensor([-1.0]), torch.tensor([0.0]), PAPER)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
def test_cuda_equals_cpu():
    tip, axis, src = (torch.tensor(a, dtype=torch.float32) for a in _random_poses(4096, 8))
    cpu = expected_cps(tip, axis, src, PAPER)
    gpu = expected_cps(tip.cuda(), axis.cuda(), src.cuda(), PAPER)
    assert gpu.device.type == "cuda"
    np.testing.assert_allclose(gpu.cpu().numpy(), cpu.numpy(), rtol=1e-5, atol=1e-5)


# ----------------------------------------------------------------------------- parameters


@pytest.mark.parametrize("field,value", [("l_mm", 0.0), ("r_mm", -1.0), ("c1", 0.0), ("c2", -0.1),
                                         ("activity_scale", -1.0), ("background_scale", float("nan")),
                                         ("l_mm", "26.5")])
def test_invalid_params_are_rejected(field, value):
    with pytest.raises(ProbeModelError, match=field):
        ProbeParams(**{field: value})
    with pytest.raises(ProbeModelError, match=field):
        PAPER.replace(**{field: value})


def test_replace_copies_and_rejects_unknown_fields():
    p = PAPER.replace(r_mm=3.0)
    assert p.r_mm == 3.0 and PAPER.r_mm == 5.0 and p.c1 == PAPER.c1
    with pytest.raises(ProbeModelError, match="no field"):
        PAPER.replace(radius=3.0)


def test_from_config_reads_the_shipped_file():
    assert ProbeParams.from_config() == PAPER
    sections = load_probe_config()
    assert set(sections) == {"probe_model", "noise", "kalman"}


def test_from_config_is_strict(tmp_path):
    path = tmp_path / "probe.yaml"
    path.write_text("probe_model:\n  r_mm: 3.0\n  activity_scale: 4.0\n")
    p = ProbeParams.from_config(str(path))
    assert p.r_mm == 3.0 and p.activity_scale == 4.0 and p.c1 == 173.78
    path.write_text("probe_model:\n  radius_mm: 3.0\n")
    with pytest.raises(ConfigError, match="radius_mm"):
        ProbeParams.from_config(str(path))
    path.write_text("probe_model:\n  l_mm: -2.0\n")
    with pytest.raises(ConfigError, match="l_mm"):
        ProbeParams.from_config(str(path))
    path.write_text("probe_modle:\n  l_mm: 2.0\n")
    with pytest.raises(ConfigError, match="probe_modle"):
        ProbeParams.from_config(str(path))
