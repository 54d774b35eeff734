"""CPS Kalman smoothing: filterpy stream vs batched numpy/torch, smoothing and step response."""
import numpy as np
import pytest
import torch

from dvrk_radioguide.config import ConfigError
from dvrk_radioguide.probe.counting_noise import NoiseModel
from dvrk_radioguide.probe.cps_filter import (
    BatchedCpsKalman,
    CpsFilterError,
    CpsKalmanFilter,
    MeasurementVariance,
)
from dvrk_radioguide.probe.probe_model import load_probe_config

DWELL = 0.1
POISSON = NoiseModel("poisson", dwell_s=DWELL)


def _default_q():
    return load_probe_config()["kalman"]["q"]


def _step_truth(low=5.0, high=20.0, steps=300):
    return np.r_[np.full(steps, low), np.full(steps, high)]


def _poisson_readings(truth, seed, streams=None):
    rate = truth if streams is None else np.tile(truth, (streams, 1))
    cps, _ = POISSON.sample(rate, np.random.default_rng(seed))
    return cps


def test_measurement_variance_follows_the_poisson_rate_with_a_floor():
    var = MeasurementVariance.poisson(DWELL, rate_floor=1.0)
    np.testing.assert_allclose(var(np.array([0.0, 0.5, 1.0, 20.0])), [10.0, 10.0, 10.0, 200.0])
    assert float(var(torch.tensor(20.0))) == pytest.approx(200.0)
    assert MeasurementVariance(fixed=3.0)(np.array([0.0, 9.0])).tolist() == [3.0, 3.0]
    paper = MeasurementVariance(noise=NoiseModel("paper", sigma_abs=0.1, sigma_rel=0.1), rate_floor=1.0)
    assert float(paper(10.0)) == pytest.approx(0.01 + 1.0)


def test_single_stream_matches_hand_computed_kalman_steps():
    kf = CpsKalmanFilter(q=2.0, measurement_variance=8.0)
    assert kf.x is None and kf.P is None
    assert kf.update(10.0) == 10.0  # the first reading is the estimate, P = R
    assert kf.P == 8.0
    # predict: P = 8 + 2 = 10; gain 10 / 18; x = 10 + (19 - 10) * 10 / 18 = 15
    assert kf.update(19.0) == pytest.approx(15.0, rel=1e-12)
    assert kf.P == pytest.approx((1 - 10 / 18.0) * 10.0, rel=1e-12)
    kf.reset(x0=4.0)
    assert kf.x == 4.0 and kf.P == 8.0


def test_single_stream_uses_the_rate_dependent_r():
    kf = CpsKalmanFilter(q=1.0, measurement_variance=MeasurementVariance.poisson(DWELL, rate_floor=1.0))
    kf.reset(x0=20.0)  # P = R(20) = 200
    p_prior = 201.0
    gain = p_prior / (p_prior + 200.0)
    assert kf.update(30.0) == pytest.approx(20.0 + gain * 10.0, rel=1e-12)
    kf.reset(x0=0.0)  # the floor: R = 1 / 0.1 = 10
    assert kf.P == pytest.approx(10.0)


@pytest.mark.parametrize("backend", ["numpy", "torch"])
def test_batched_equals_filterpy_streams(backend):
    q = _default_q()
    var = MeasurementVariance.poisson(DWELL, rate_floor=1.0)
    n, steps = 6, 150
    rng = np.random.default_rng(11)
    truth = np.stack([np.interp(np.arange(steps), [0, 60, 61, steps], [lvl, lvl, 3 * lvl + 2, 3 * lvl + 2])
                      for lvl in rng.uniform(0.3, 30.0, n)])
    z = _poisson_readings(truth, seed=12)
    singles = [CpsKalmanFilter(q, var) for _ in range(n)]
    like = torch.zeros(1, dtype=torch.float64) if backend == "torch" else None
    batched = BatchedCpsKalman(n, q, var, like=like)
    reset_mask = np.array([True, False, True, False, False, False])
    for k in range(steps):
        if k == 90:  # restart some streams mid-way: two from nothing, one at a given level
            for i in np.flatnonzero(reset_mask):
                singles[i].reset()
            singles[3].reset(x0=7.5)
            batched.reset(mask=reset_mask)
            batched.reset(mask=np.arange(n) == 3, x0=7.5)
        zk = z[:, k] if backend == "numpy" else torch.tensor(z[:, k])
        out = batched.update(zk)
        want = np.array([f.update(z[i, k]) for i, f in enumerate(singles)])
        got = out if backend == "numpy" else out.numpy()
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-9)
        np.testing.assert_allclose(np.asarray(batched.P), [f.P for f in singles], rtol=0, atol=1e-9)
    assert isinstance(out, torch.Tensor) == (backend == "torch")


def test_poisson_step_is_smoothed_and_followed():
    """5 cps then 20 cps, 0.1 s dwell, default config q, one seeded stream.

    Flat parts skip the 40 steps after each start. Bounds: filtered RMSE <= 0.5 of the raw RMSE
    on each flat part; the filtered value reaches 18 cps (within 10 % of 20) within 40 steps of
    the step; and over 500 seeded streams the mean response is within 10 % of 20 cps within
    25 steps (2.5 s) of the step and stays there.
    """
    q = _default_q()
    var = MeasurementVariance(noise=POISSON, rate_floor=load_probe_config()["kalman"]["rate_floor"])
    truth = _step_truth()
    z = _poisson_readings(truth, seed=2024)
    kf = CpsKalmanFilter(q, var)
    out = np.array([kf.update(v) for v in z])
    skip, step = 40, 300
    for part in (slice(skip, step), slice(step + skip, 2 * step)):
        raw = np.sqrt(np.mean((z[part] - truth[part]) ** 2))
        filt = np.sqrt(np.mean((out[part] - truth[part]) ** 2))
        assert filt <= 0.5 * raw, (filt, raw)
    reached = np.flatnonzero(out[step:] >= 18.0)
    assert reached.size and reached[0] <= 40, reached[:1]

    streams = 500
    zs = _poisson_readings(truth, seed=2025, streams=streams)
    batched = BatchedCpsKalman(streams, q, var)
    outs = np.stack([batched.update(zs[:, k]).copy() for k in range(2 * step)], axis=1)
    mean = outs[:, step:].mean(axis=0)
    assert np.all(np.abs(mean[25:] - 20.0) <= 2.0)


def test_from_config_follows_the_noise_model(tmp_path):
    kf = CpsKalmanFilter.from_config(noise=POISSON)
    assert kf.q == _default_q()
    assert float(kf.variance(20.0)) == pytest.approx(200.0)
    kf_none = CpsKalmanFilter.from_config(noise=NoiseModel("none"))
    assert kf_none.variance.fixed == load_probe_config()["kalman"]["r_fixed"]
    kf_paper = BatchedCpsKalman.from_config(4)  # the config's own noise section (paper)
    assert kf_paper.variance.noise.kind == "paper"
    path = tmp_path / "probe.yaml"
    path.write_text("kalman:\n  q: 0.5\n  r_mode: fixed\n  r_fixed: 4.0\n")
    kf = CpsKalmanFilter.from_config(str(path), noise=POISSON)
    assert kf.q == 0.5 and kf.variance.fixed == 4.0
    path.write_text("kalman:\n  r_mode: noise\n")
    with pytest.raises(ConfigError, match="r_mode"):
        CpsKalmanFilter.from_config(str(path), noise=NoiseModel("none"))
    path.write_text("kalman:\n  qq: 1.0\n")
    with pytest.raises(ConfigError, match="qq"):
        CpsKalmanFilter.from_config(str(path))


def test_bad_input():
    var = MeasurementVariance.poisson(DWELL)
    with pytest.raises(CpsFilterError, match="finite"):
        CpsKalmanFilter(1.0, var).update(float("nan"))
    with pytest.raises(CpsFilterError, match="q"):
        CpsKalmanFilter(-1.0, var)
    with pytest.raises(CpsFilterError, match="none"):
        MeasurementVariance(noise=NoiseModel("none"))
    with pytest.raises(CpsFilterError, match="shape"):
        BatchedCpsKalman(3, 1.0, var).update(np.ones(4))
    b = BatchedCpsKalman(3, 1.0, var)
    b.update(np.ones(3))
    with pytest.raises(CpsFilterError, match="finite"):
        b.update(np.array([1.0, np.inf, 1.0]))
    with pytest.raises(CpsFilterError, match="mask"):
        b.reset(mask=np.ones(2, dtype=bool))


def test_batched_torch_float32_keeps_type():
    var = MeasurementVariance.poisson(DWELL)
    b = BatchedCpsKalman(5, 2.0, var)
    out = b.update(torch.full((5,), 10.0))
    assert out.dtype == torch.float32 and torch.equal(out, torch.full((5,), 10.0))
    out = b.update(torch.zeros(5))
    assert out.dtype == torch.float32 and bool(torch.all(out < 10.0))
    b.reset(mask=torch.tensor([True, False, False, False, False]))
    assert b.ready.tolist() == [False, True, True, True, True]


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
def test_batched_cuda_equals_cpu():
    var = MeasurementVariance.poisson(DWELL)
    z = torch.tensor(_poisson_readings(np.full((64, 50), 8.0), seed=3))
    cpu, gpu = BatchedCpsKalman(64, 2.0, var), BatchedCpsKalman(64, 2.0, var, like=z.cuda())
    for k in range(50):
        a = cpu.update(z[:, k])
        b = gpu.update(z[:, k].cuda())
    assert b.device.type == "cuda"
    np.testing.assert_allclose(b.cpu().numpy(), a.numpy(), atol=1e-9)
