"""Noise models: seeded reproducibility, Poisson statistics, the paper's small Gaussian."""
import math

import numpy as np
import pytest
import torch

from dvrk_radioguide.config import ConfigError
from dvrk_radioguide.probe.counting_noise import NoiseModel, NoiseModelError

N = 200000  # samples for the statistical checks


def test_none_returns_the_rate():
    rate = np.array([[0.0, 1.5], [20.0, 87.2]])
    cps, counts = NoiseModel("none").sample(rate, np.random.default_rng(0))
    np.testing.assert_array_equal(cps, rate)
    np.testing.assert_array_equal(counts, 0.0)
    t_cps, t_counts = NoiseModel("none").sample(torch.tensor(rate), None)
    assert torch.equal(t_cps, torch.tensor(rate)) and torch.equal(t_counts, torch.zeros(2, 2, dtype=torch.float64))


@pytest.mark.parametrize("kind", ["paper", "poisson"])
def test_numpy_seeded_reproducibility(kind):
    model = NoiseModel(kind)
    rate = np.linspace(0.0, 50.0, 64).reshape(8, 8)
    a = model.sample(rate, np.random.default_rng(42))
    b = model.sample(rate, np.random.default_rng(42))
    c = model.sample(rate, np.random.default_rng(43))
    np.testing.assert_array_equal(a[0], b[0])
    np.testing.assert_array_equal(a[1], b[1])
    assert not np.array_equal(a[0], c[0])
    assert a[0].shape == rate.shape and a[1].shape == rate.shape


@pytest.mark.parametrize("kind", ["paper", "poisson"])
def test_torch_seeded_reproducibility_and_types(kind):
    model = NoiseModel(kind)
    rate = torch.linspace(0.0, 50.0, 60, dtype=torch.float32).reshape(3, 4, 5)
    a = model.sample(rate, torch.Generator().manual_seed(7))
    b = model.sample(rate, torch.Generator().manual_seed(7))
    c = model.sample(rate, torch.Generator().manual_seed(8))
    assert torch.equal(a[0], b[0]) and torch.equal(a[1], b[1])
    assert not torch.equal(a[0], c[0])
    for x in a:
        assert isinstance(x, torch.Tensor) and x.dtype == torch.float32 and x.shape == rate.shape


def test_scalar_input_gives_floats():
    cps, counts = NoiseModel("poisson").sample(3.0, np.random.default_rng(0))
    assert isinstance(cps, float) and isinstance(counts, float)
    assert cps == counts / 0.1


@pytest.mark.parametrize("rate,dwell", [(20.0, 0.1), (0.5, 0.1), (87.0, 1.0)])
def test_poisson_mean_and_variance_numpy(rate, dwell):
    model = NoiseModel("poisson", dwell_s=dwell)
    cps, counts = model.sample(np.full(N, rate), np.random.default_rng(123))
    np.testing.assert_array_equal(counts, np.round(counts))
    np.testing.assert_allclose(cps, counts / dwell)
    var = model.variance(rate)
    assert var == pytest.approx(rate / dwell)
    # Mean: within 4 standard errors. Sample variance: within 3 % (its own relative standard
    # error is below 0.5 % for these rates and N; 3 % is > 6 of them).
    assert abs(cps.mean() - rate) < 4.0 * math.sqrt(var / N)
    assert cps.var() == pytest.approx(var, rel=0.03)


def test_poisson_mean_and_variance_torch():
    model = NoiseModel("poisson", dwell_s=0.1)
    rate = 20.0
    cps, counts = model.sample(torch.full((N,), rate, dtype=torch.float64), torch.Generator().manual_seed(5))
    assert torch.equal(counts, torch.round(counts))
    var = rate / 0.1
    assert abs(float(cps.mean()) - rate) < 4.0 * math.sqrt(var / N)
    assert float(cps.var()) == pytest.approx(var, rel=0.03)


def test_paper_noise_statistics_and_clip():
    model = NoiseModel("paper", sigma_abs=0.05, sigma_rel=0.02)
    rate = 30.0  # far from 0: the clip never acts
    cps, counts = model.sample(np.full(N, rate), np.random.default_rng(9))
    np.testing.assert_array_equal(counts, 0.0)
    var = model.variance(rate)
    assert var == pytest.approx(0.05 ** 2 + (0.02 * 30.0) ** 2)
    assert abs(cps.mean() - rate) < 4.0 * math.sqrt(var / N)
    assert cps.var() == pytest.approx(var, rel=0.03)
    low, _ = model.sample(np.zeros(1000), np.random.default_rng(1))
    assert np.all(low >= 0.0) and np.any(low > 0.0)
    t_low, _ = model.sample(torch.zeros(1000), torch.Generator().manual_seed(1))
    assert bool(torch.all(t_low >= 0.0))


def test_paper_noise_is_far_below_counting_statistics():
    paper, poisson = NoiseModel("paper"), NoiseModel("poisson", dwell_s=0.1)
    for rate in (0.3, 1.0, 10.0, 87.0):
        assert paper.variance(rate) < poisson.variance(rate) / 50.0


def test_variance_is_array_agnostic():
    model = NoiseModel("poisson", dwell_s=0.2)
    np.testing.assert_allclose(model.variance(np.array([1.0, 4.0])), [5.0, 20.0])
    assert torch.allclose(model.variance(torch.tensor([1.0, 4.0])), torch.tensor([5.0, 20.0]))
    assert NoiseModel("none").variance(3.0) == 0.0


def test_bad_input():
    with pytest.raises(NoiseModelError, match="kind"):
        NoiseModel("gauss")
    with pytest.raises(NoiseModelError, match="dwell_s"):
        NoiseModel("poisson", dwell_s=0.0)
    with pytest.raises(NoiseModelError, match="sigma_rel"):
        NoiseModel("paper", sigma_rel=-0.1)
    model = NoiseModel("poisson")
    with pytest.raises(NoiseModelError, match=">= 0"):
        model.sample(np.array([1.0, -1.0]), np.random.default_rng(0))
    with pytest.raises(NoiseModelError, match="finite"):
        model.sample(torch.tensor([float("nan")]), torch.Generator())
    with pytest.raises(TypeError, match="numpy.random.Generator"):
        model.sample(np.ones(3), torch.Generator())
    with pytest.raises(TypeError, match="torch.Generator"):
        model.sample(torch.ones(3), np.random.default_rng(0))
    with pytest.raises(TypeError, match="Generator"):
        model.sample(np.ones(3), None)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
def test_cuda_sampling():
    model = NoiseModel("poisson")
    rate = torch.full((N,), 20.0, device="cuda")
    cps, _ = model.sample(rate, torch.Generator(device="cuda").manual_seed(0))
    assert cps.device.type == "cuda"
    assert abs(float(cps.mean()) - 20.0) < 4.0 * math.sqrt(200.0 / N)


def test_from_config(tmp_path):
    model = NoiseModel.from_config()
    assert model.kind == "paper" and model.dwell_s == 0.1
    path = tmp_path / "probe.yaml"
    path.write_text("noise:\n  kind: poisson\n  dwell_s: 0.5\n")
    model = NoiseModel.from_config(str(path))
    assert (model.kind, model.dwell_s) == ("poisson", 0.5)
    assert "Poisson" in model.describe() and "0.5 s" in model.describe()
    path.write_text("noise:\n  kind: gaussian\n")
    with pytest.raises(ConfigError, match="kind"):
        NoiseModel.from_config(str(path))
    path.write_text("noise:\n  dwell: 0.5\n")
    with pytest.raises(ConfigError, match="dwell"):
        NoiseModel.from_config(str(path))
