"""What a probe reading adds to the expected rate: three noise models, seeded, numpy or torch.

- ``none``: the reading is the expected rate.
- ``paper``: the paper's "simulated background noise": a small Gaussian with an absolute and a
  relative part, clipped at 0. Its magnitude is our guess (the paper gives none); it is far
  below counting statistics and is what the paper's 30-70 mm results need. Use it to reproduce
  the paper, and say so.
- ``poisson``: counting statistics, the realistic model: a dwell of ``dwell_s`` seconds collects
  counts ~ Poisson(rate * dwell_s), and the reading is counts / dwell_s.

``sample`` takes a seeded ``numpy.random.Generator`` for numpy input and a ``torch.Generator``
(on the tensor's device) for torch input; nothing draws from global random state.
"""
import math

import numpy as np
from scipy.special import gammaln, log_ndtr

from ..array_backend import is_torch
from ..config import ConfigError
from .probe_config import KINDS, default_path, load_probe_config

class NoiseModelError(ValueError):
    """A noise model or an input it cannot use."""


class NoiseModel:
    """A probe reading's noise; ``sample(rate, generator)`` returns ``(cps, counts)``."""

    def __init__(self, kind, dwell_s=0.1, sigma_abs=0.01, sigma_rel=0.02):
        if kind not in KINDS:
            raise NoiseModelError("noise kind %r is not one of %s" % (kind, list(KINDS)))
        for name, value, low_ok in (("dwell_s", dwell_s, False), ("sigma_abs", sigma_abs, True),
                                    ("sigma_rel", sigma_rel, True)):
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) \
                    or value < 0 or (value == 0 and not low_ok):
                raise NoiseModelError("NoiseModel %s must be a finite number %s 0, got %r"
                                      % (name, ">=" if low_ok else ">", value))
        self.kind = kind
        self.dwell_s = float(dwell_s)
        self.sigma_abs = float(sigma_abs)
        self.sigma_rel = float(sigma_rel)

    def __repr__(self):
        return "NoiseModel(%r, dwell_s=%g, sigma_abs=%g, sigma_rel=%g)" % (
            self.kind, self.dwell_s, self.sigma_abs, self.sigma_rel)

    def describe(self):
        """One line for a figure caption or a log."""
        if self.kind == "poisson":
            return "Poisson counting statistics, dwell %g s" % self.dwell_s
        if self.kind == "paper":
            return "paper's simulated background noise (Gaussian %g cps + %g%% of rate, far below counting statistics)" % (
                self.sigma_abs, 100.0 * self.sigma_rel)
        return "no noise"

    @classmethod
    def from_config(cls, path=None):
        """Read section ``noise`` of config/probe.yaml (or of ``path``)."""
        section = load_probe_config(path)["noise"]
        try:
            return cls(**section)
        except NoiseModelError as exc:
            raise ConfigError("%s: noise: %s" % (path or default_path(), exc))

    def variance(self, rate):
        """Variance of one cps reading at this expected rate (before the paper model's clip)."""
        if self.kind == "poisson":
            return rate / self.dwell_s
        if self.kind == "paper":
            return self.sigma_abs ** 2 + (self.sigma_rel * rate) ** 2
        return rate * 0.0

    def log_likelihood(self, rate, cps, counts=None):
        """log p(reading | expected rate), exact, elementwise (numpy, Python numbers or torch).

        ``poisson``: the reading is ``counts`` (or, without them, ``cps * dwell_s`` rounded, which
        recovers the counts of a reading made by ``sample``): k log(mu) - mu - log k!, mu =
        rate * dwell_s. ``paper``: a Gaussian of variance ``variance(rate)`` clipped at 0: its
        density at a positive reading, the probability Phi(-rate / sd) of a reading of 0, -inf
        below 0. ``none`` (a reading equal to the rate) has no density; it is scored as ``paper``
        with this model's sigmas, a model-error allowance, which is what the Bayesian modes use.
        """
        if is_torch(rate) or is_torch(cps) or is_torch(counts):
            import torch

            ref = next(v for v in (rate, cps, counts) if is_torch(v))
            dtype = ref.dtype if ref.is_floating_point() else torch.float64

            def t(x):
                return torch.as_tensor(x, dtype=dtype, device=ref.device)

            rate, cps = t(rate), t(cps)
            counts = None if counts is None else t(counts)
            lgamma, log, where, sqrt, rint = torch.lgamma, torch.log, torch.where, torch.sqrt, torch.round
            lndtr = torch.special.log_ndtr
        else:
            rate, cps = np.asarray(rate, dtype=float), np.asarray(cps, dtype=float)
            counts = None if counts is None else np.asarray(counts, dtype=float)
            lgamma, log, where, sqrt, rint, lndtr = gammaln, np.log, np.where, np.sqrt, np.rint, log_ndtr
        if self.kind == "poisson":
            k = rint(cps * self.dwell_s) if counts is None else counts
            mu = rate * self.dwell_s
            # k log(mu) is 0 for k = 0 even at mu = 0 (a reading of 0 at zero rate is certain)
            klog = where(k > 0, k * log(where(mu > 0, mu, 1.0)), 0.0 * mu)
            out = klog - mu - lgamma(k + 1.0)
            return where((k > 0) & (mu <= 0), -np.inf + 0.0 * mu, out)
        var = self.sigma_abs ** 2 + (self.sigma_rel * rate) ** 2
        sd = sqrt(var)
        dens = -0.5 * log(2.0 * np.pi * var) - (cps - rate) ** 2 / (2.0 * var)
        zero = lndtr(-rate / sd)
        return where(cps > 0, dens, where(cps == 0, zero, -np.inf + 0.0 * rate))

    def sample(self, rate, generator=None, check=True):
        """Draw one reading per element of ``rate``: returns ``(cps, counts)``, same type and shape.

        ``counts`` holds the (integer-valued, float) counts for ``poisson`` and zeros otherwise.
        ``check`` rejects negative or non-finite rates (a sync on CUDA).
        """
        if is_torch(rate):
            return self._sample_torch(rate, generator, check)
        scalar = np.ndim(rate) == 0 and not isinstance(rate, np.ndarray)
        rate_a = np.asarray(rate)
        if rate_a.dtype.kind != "f":
            rate_a = rate_a.astype(np.float64)
        if check:
            _check_rates(bool(np.all(np.isfinite(rate_a))), bool(np.any(rate_a < 0)))
        if self.kind != "none" and not isinstance(generator, np.random.Generator):
            raise TypeError("numpy rates need a seeded numpy.random.Generator, got %r" % type(generator).__name__)
        counts = np.zeros_like(rate_a)
        if self.kind == "none":
            cps = rate_a.copy()
        elif self.kind == "paper":
            sigma = np.sqrt(self.variance(rate_a))
            cps = np.asarray(np.maximum(rate_a + sigma * generator.standard_normal(rate_a.shape), 0.0),
                             dtype=rate_a.dtype)
        else:
            counts = np.asarray(generator.poisson(rate_a * self.dwell_s)).astype(rate_a.dtype)
            cps = counts / rate_a.dtype.type(self.dwell_s)
        if scalar:
            return float(cps), float(counts)
        return cps, counts

    def _sample_torch(self, rate, generator, check):
        import torch

        if not rate.is_floating_point():
            rate = rate.to(torch.get_default_dtype())
        if check:
            _check_rates(bool(torch.isfinite(rate).all()), bool((rate < 0).any()))
        if self.kind != "none" and not isinstance(generator, torch.Generator):
            raise TypeError("torch rates need a seeded torch.Generator, got %r" % type(generator).__name__)
        counts = torch.zeros_like(rate)
        if self.kind == "none":
            return rate.clone(), counts
        if generator.device.type != rate.device.type:
            raise TypeError("the torch.Generator is on %s but the rates are on %s" % (generator.device, rate.device))
        if self.kind == "paper":
            sigma = torch.sqrt(self.variance(rate))
            noise = torch.randn(rate.shape, generator=generator, dtype=rate.dtype, device=rate.device)
            return torch.clamp(rate + sigma * noise, min=0.0), counts
        counts = torch.poisson(rate * self.dwell_s, generator=generator)
        return counts / self.dwell_s, counts


def _check_rates(finite, negative):
    if not finite:
        raise NoiseModelError("noise sample: rates must be finite")
    if negative:
        raise NoiseModelError("noise sample: rates must be >= 0 cps")
