"""Kalman smoothing of the probe's count rate.

State: the true rate x (cps), modelled as a random walk, x_k = x_{k-1} + w with Var(w) = q
(cps^2 per step). Measurement: the reading z = x + v, with Var(v) = R tied to the noise model at
the current estimate, R = noise.variance(max(x, rate_floor)) (for Poisson counting over a dwell
of T seconds that is max(x, rate_floor) / T), or a fixed R. The floor keeps R from collapsing when
the estimate touches 0 (R = 0 would make the filter copy every raw reading).

``CpsKalmanFilter`` is one stream on filterpy's KalmanFilter; ``BatchedCpsKalman`` does the
same arithmetic (Joseph-form update, like filterpy) on numpy or torch arrays of shape (N,) for the
batched simulator. A filter that has no estimate yet (after construction, or ``reset`` without
``x0``) takes its first reading as the estimate, with P = R(reading).
"""
import math

import numpy as np

from ..array_backend import array_ops, is_torch
from ..config import ConfigError
from .counting_noise import NoiseModel
from .probe_config import default_path, load_probe_config

class CpsFilterError(ValueError):
    """A filter set-up or a reading the filter cannot use."""


class MeasurementVariance:
    """R as a function of the current rate estimate (array-agnostic), or a constant."""

    def __init__(self, noise=None, fixed=None, rate_floor=1.0):
        if (noise is None) == (fixed is None):
            raise CpsFilterError("MeasurementVariance needs exactly one of noise= or fixed=")
        if fixed is not None and not (isinstance(fixed, (int, float)) and math.isfinite(fixed) and fixed > 0):
            raise CpsFilterError("fixed measurement variance must be a finite number > 0, got %r" % (fixed,))
        if noise is not None and noise.kind == "none":
            raise CpsFilterError("noise kind 'none' has no measurement variance; use a fixed one")
        if not (isinstance(rate_floor, (int, float)) and math.isfinite(rate_floor) and rate_floor > 0):
            raise CpsFilterError("rate_floor must be a finite number > 0 cps, got %r" % (rate_floor,))
        self.noise = noise
        self.fixed = None if fixed is None else float(fixed)
        self.rate_floor = float(rate_floor)

    @classmethod
    def poisson(cls, dwell_s, rate_floor=1.0):
        """R = max(x, rate_floor) / dwell_s."""
        return cls(noise=NoiseModel("poisson", dwell_s=dwell_s), rate_floor=rate_floor)

    def __call__(self, x):
        if self.fixed is not None:
            return x * 0.0 + self.fixed
        return self.noise.variance(array_ops(x).maximum(x, self.rate_floor))

    def __repr__(self):
        if self.fixed is not None:
            return "MeasurementVariance(fixed=%g)" % self.fixed
        return "MeasurementVariance(%r, rate_floor=%g)" % (self.noise, self.rate_floor)


def _variance_from_config(section, noise, path):
    mode = section["r_mode"]
    if mode == "fixed" or (mode == "auto" and noise.kind == "none"):
        return MeasurementVariance(fixed=section["r_fixed"])
    if noise.kind == "none":
        raise ConfigError("%s: kalman.r_mode is 'noise' but the noise model is 'none'; use auto or fixed"
                          % (path or default_path()))
    return MeasurementVariance(noise=noise, rate_floor=section["rate_floor"])


def _as_variance(measurement_variance):
    if isinstance(measurement_variance, MeasurementVariance):
        return measurement_variance
    if isinstance(measurement_variance, (int, float)) and not isinstance(measurement_variance, bool):
        return MeasurementVariance(fixed=float(measurement_variance))
    raise CpsFilterError("measurement_variance must be a MeasurementVariance or a number, got %r"
                         % (measurement_variance,))


def _check_q(q):
    if isinstance(q, bool) or not isinstance(q, (int, float)) or not math.isfinite(q) or q < 0:
        raise CpsFilterError("process noise q must be a finite number >= 0 (cps^2 per step), got %r" % (q,))
    return float(q)


class CpsKalmanFilter:
    """One CPS stream smoothed by filterpy's KalmanFilter (1-D random walk)."""

    def __init__(self, q, measurement_variance, x0=None):
        self.q = _check_q(q)
        self.variance = _as_variance(measurement_variance)
        from filterpy.kalman import KalmanFilter  # here, so loading config/probe.yaml needs no filterpy

        self.kf = KalmanFilter(dim_x=1, dim_z=1)
        self.kf.F = np.array([[1.0]])
        self.kf.H = np.array([[1.0]])
        self.kf.Q = np.array([[self.q]])
        self.reset(x0)

    @classmethod
    def from_config(cls, path=None, noise=None):
        """Section ``kalman`` of config/probe.yaml; R follows ``noise`` (default: section ``noise``)."""
        section = load_probe_config(path)["kalman"]
        noise = NoiseModel.from_config(path) if noise is None else noise
        return cls(section["q"], _variance_from_config(section, noise, path))

    def reset(self, x0=None):
        """Forget the estimate; with ``x0`` start from it (P = R(x0)), else from the next reading."""
        if x0 is None:
            self._ready = False
            self.kf.x = np.zeros((1, 1))
            self.kf.P = np.zeros((1, 1))
            return
        x0 = _finite_float(x0, "x0")
        self.kf.x = np.array([[x0]])
        self.kf.P = np.array([[float(self.variance(x0))]])
        self._ready = True

    def update(self, z):
        """Fold in one reading (cps); returns the filtered rate."""
        z = _finite_float(z, "reading")
        if not self._ready:
            self.reset(z)
            return z
        self.kf.predict()
        self.kf.update(z, R=float(self.variance(float(self.kf.x[0, 0]))))
        return float(self.kf.x[0, 0])

    @property
    def x(self):
        """The filtered rate (cps), None before the first reading."""
        return float(self.kf.x[0, 0]) if self._ready else None

    @property
    def P(self):
        """Its variance (cps^2), None before the first reading."""
        return float(self.kf.P[0, 0]) if self._ready else None


def _finite_float(value, name):
    try:
        value = float(value)
    except (TypeError, ValueError):
        raise CpsFilterError("%s must be a number, got %r" % (name, value))
    if not math.isfinite(value):
        raise CpsFilterError("%s must be finite, got %r" % (name, value))
    return value


class BatchedCpsKalman:
    """N independent CPS streams, the arithmetic of ``CpsKalmanFilter`` on numpy or torch (N,).

    The arrays' kind (numpy, or torch with its dtype and device) comes from ``like`` or, failing
    that, from the first array handed to ``update``/``reset``; numpy float64 otherwise.
    """

    def __init__(self, n, q, measurement_variance, like=None):
        if isinstance(n, bool) or not isinstance(n, int) or n < 1:
            raise CpsFilterError("BatchedCpsKalman needs n >= 1 streams, got %r" % (n,))
        self.n = n
        self.q = _check_q(q)
        self.variance = _as_variance(measurement_variance)
        self._x = self._P = self._ready = None
        if like is not None:
            self._allocate(like)

    @classmethod
    def from_config(cls, n, path=None, noise=None, like=None):
        section = load_probe_config(path)["kalman"]
        noise = NoiseModel.from_config(path) if noise is None else noise
        return cls(n, section["q"], _variance_from_config(section, noise, path), like=like)

    def _allocate(self, like):
        if is_torch(like):
            import torch

            dtype = like.dtype if like.is_floating_point() else torch.get_default_dtype()
            self._x = torch.zeros(self.n, dtype=dtype, device=like.device)
            self._ready = torch.zeros(self.n, dtype=torch.bool, device=like.device)
        else:
            like = np.asarray(like)
            dtype = like.dtype if like.dtype.kind == "f" else np.float64
            self._x = np.zeros(self.n, dtype=dtype)
            self._ready = np.zeros(self.n, dtype=bool)
        self._P = self._x * 0.0

    def _as_state(self, value, name):
        """``value`` as an array of the state's kind, broadcast to (N,)."""
        ops = array_ops(self._x)
        out = ops.asarray(value, like=self._x)
        if is_torch(out):
            out = out.to(self._x.dtype).expand(self.n) if out.dim() == 0 else out.to(self._x.dtype)
        else:
            out = out.astype(self._x.dtype, copy=False)
            out = np.broadcast_to(out, (self.n,)) if out.ndim == 0 else out
        if tuple(out.shape) != (self.n,):
            raise CpsFilterError("%s must have shape (%d,), got %s" % (name, self.n, tuple(out.shape)))
        return out

    def _as_mask(self, mask):
        if is_torch(self._x):
            import torch

            if mask is None:
                return torch.ones(self.n, dtype=torch.bool, device=self._x.device)
            mask = torch.as_tensor(mask, device=self._x.device) != 0
        else:
            mask = np.ones(self.n, dtype=bool) if mask is None else np.asarray(mask) != 0
        if tuple(mask.shape) != (self.n,):
            raise CpsFilterError("mask must have shape (%d,), got %s" % (self.n, tuple(mask.shape)))
        return mask

    def reset(self, mask=None, x0=None):
        """Forget the estimate of the streams in ``mask`` (all by default).

        With ``x0`` (scalar or (N,)) they restart from it with P = R(x0); without, each takes its
        next reading as the estimate.
        """
        if self._x is None:
            if x0 is None:
                return  # nothing to forget yet
            self._allocate(x0)
        mask = self._as_mask(mask)
        if x0 is None:
            self._ready = self._ready & ~mask
            return
        ops = array_ops(self._x)
        x0 = self._as_state(x0, "x0")
        self._x = ops.where(mask, x0, self._x)
        self._P = ops.where(mask, self.variance(x0), self._P)
        self._ready = self._ready | mask

    def update(self, z, check=True):
        """Fold in one reading per stream (shape (N,)); returns the filtered rates.

        ``check`` rejects non-finite readings (a sync on CUDA).
        """
        if self._x is None:
            self._allocate(z)
        z = self._as_state(z, "readings")
        ops = array_ops(self._x)
        if check and not ops.all_finite(z):
            raise CpsFilterError("readings must be finite")
        p_prior = self._P + self.q
        r = self.variance(self._x)
        gain = p_prior / (p_prior + r)
        x_new = self._x + gain * (z - self._x)
        p_new = (1.0 - gain) ** 2 * p_prior + gain ** 2 * r
        self._x = ops.where(self._ready, x_new, z)
        self._P = ops.where(self._ready, p_new, self.variance(z))
        self._ready = self._ready | True
        return self._x

    @property
    def x(self):
        """Filtered rates (N,) (zeros where a stream has no estimate yet, see ``ready``)."""
        return self._x

    @property
    def P(self):
        return self._P

    @property
    def ready(self):
        """Which streams hold an estimate."""
        return self._ready
