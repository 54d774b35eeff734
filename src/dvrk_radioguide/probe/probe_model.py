"""The gamma probe's response: the Corrected Solid Angle Model, eqs. (1)-(2) of the paper.

    a = s * C1 * 1/2 * (1 - 1/sqrt(r^2/d^2 + 1)) * f(alpha) + b * C2
    f(alpha) = 1                       if alpha <= atan(2r/l)
             = 2r / (l * tan(alpha))   otherwise

with d the probe-source distance and r, l the detector's effective radius and interaction length,
all in millimetres (the paper's units; positions enter in metres and are converted here).
``s`` (activity scale) and ``b`` (background scale) are ours: they change the source strength and
the background without refitting C1 and C2.

One implementation serves numpy arrays, Python numbers and torch tensors (any batch shape,
float32/float64, CPU or CUDA): ``array_ops`` picks a tiny backend from the input type, and every
formula below is written once against it.

Edge cases, all continuous limits of the equations:
- the geometric term is evaluated as (r/q) (r/(q + d)) with q = sqrt(r^2 + d^2), which equals
  1 - d/sqrt(r^2 + d^2) but neither divides by d nor cancels at large d: d = 0 gives 1/2, the
  contact value; the result is never negative;
- alpha >= 90 deg (the source at or behind the detector face) gives f = 0, background only
  (2r/(l tan alpha) tends to 0 at 90 deg, so f is continuous there);
- alpha is unsigned: a negative angle is taken as its magnitude;
- ``detection_geometry`` returns alpha = 0 when the source sits on the tip (d = 0).
"""
import dataclasses
import math

import numpy as np

from ..array_backend import array_ops
from ..config import ConfigError
from .probe_config import default_path, load_probe_config

HALF_PI = math.pi / 2.0


class ProbeModelError(ValueError):
    """Probe model parameters or inputs that the model cannot use."""


# --------------------------------------------------------------------------------------------
# Parameters


@dataclasses.dataclass(frozen=True)
class ProbeParams:
    """Parameters of the Corrected Solid Angle Model (lengths in mm, rates in cps).

    l_mm, c1, c2: the paper's fit to its Co-57 calibration (26.5 mm, 173.78, 0.29).
    r_mm: the detector's effective radius, which the paper does not give; 5 mm is our choice
    (a crystal of about 10 mm diameter, the most a drop-in probe passing a 12 mm trocar holds;
    see config/probe.yaml and docs/probe_model.md).
    activity_scale, background_scale: multiply the source and the background term.
    """

    l_mm: float = 26.5
    c1: float = 173.78
    c2: float = 0.29
    r_mm: float = 5.0
    activity_scale: float = 1.0
    background_scale: float = 1.0

    def __post_init__(self):
        for name in ("l_mm", "c1", "r_mm"):
            _check_param(name, getattr(self, name), positive=True)
        for name in ("c2", "activity_scale", "background_scale"):
            _check_param(name, getattr(self, name), positive=False)

    @property
    def threshold_rad(self):
        """Half-angle atan(2r/l) of the cone within which f = 1."""
        return math.atan2(2.0 * self.r_mm, self.l_mm)

    @property
    def contact_cps(self):
        """Expected rate with the source on the tip, on axis (d = 0)."""
        return self.activity_scale * self.c1 * 0.5 + self.background_scale * self.c2

    @property
    def background_cps(self):
        return self.background_scale * self.c2

    def replace(self, **kw):
        """A copy with some fields changed (validated like a new one)."""
        unknown = sorted(set(kw) - set(f.name for f in dataclasses.fields(self)))
        if unknown:
            raise ProbeModelError("ProbeParams has no field(s) %s" % unknown)
        return dataclasses.replace(self, **kw)

    def as_dict(self):
        return dataclasses.asdict(self)

    @classmethod
    def from_config(cls, path=None):
        """Read section ``probe_model`` of config/probe.yaml (or of ``path``)."""
        section = load_probe_config(path)["probe_model"]
        try:
            return cls(**section)
        except ProbeModelError as exc:
            raise ConfigError("%s: probe_model: %s" % (path or default_path(), exc))


def _check_param(name, value, positive):
    if isinstance(value, bool) or not isinstance(value, (int, float, np.floating, np.integer)):
        raise ProbeModelError("ProbeParams.%s must be a number, got %r" % (name, value))
    value = float(value)
    if not math.isfinite(value):
        raise ProbeModelError("ProbeParams.%s must be finite, got %r" % (name, value))
    if positive and value <= 0.0:
        raise ProbeModelError("ProbeParams.%s must be > 0, got %r" % (name, value))
    if not positive and value < 0.0:
        raise ProbeModelError("ProbeParams.%s must be >= 0, got %r" % (name, value))


# --------------------------------------------------------------------------------------------
# The model


def angle_factor(alpha_rad, params, ops=None):
    """f(alpha), eq. (2): 1 inside the cone atan(2r/l), 2r/(l tan alpha) outside, 0 from 90 deg."""
    ops = ops or array_ops(alpha_rad)
    alpha = ops.abs(ops.asarray(alpha_rad))
    ratio = 2.0 * params.r_mm / params.l_mm
    threshold = math.atan(ratio)
    # Clamping keeps sin() away from 0 and cos() non-negative in the branch where() discards.
    clamped = ops.clip(alpha, threshold, HALF_PI)
    outside = ops.minimum(ratio * ops.cos(clamped) / ops.sin(clamped), 1.0)
    f = ops.where(alpha <= threshold, 1.0, outside)
    return ops.where(alpha >= HALF_PI, 0.0, f)


def geometric_term(d_mm, params, ops=None):
    """1/2 (1 - 1/sqrt(r^2/d^2 + 1)), the solid-angle fraction, stable for d = 0 and d >> r."""
    ops = ops or array_ops(d_mm)
    d = ops.abs(ops.asarray(d_mm))
    r = params.r_mm
    q = ops.hypot(d, r)  # sqrt(r^2 + d^2) without overflow
    return 0.5 * (r / q) * (r / (q + d))


def expected_cps_dist_angle(d_mm, alpha_rad, params=None, validate=True):
    """Expected count rate (cps) at distance ``d_mm`` and detection angle ``alpha_rad``.

    ``validate`` checks that the inputs are finite and d >= 0 (raising ProbeModelError); on CUDA
    that check synchronises, so hot loops that already trust their inputs may turn it off.
    """
    params = ProbeParams() if params is None else params
    ops = array_ops(d_mm, alpha_rad)
    d = ops.asarray(d_mm)
    alpha = ops.asarray(alpha_rad, like=d)
    if validate:
        if not ops.all_finite(d) or not ops.all_finite(alpha):
            raise ProbeModelError("expected_cps: distance and angle must be finite")
        if ops.any_true(d < 0):
            raise ProbeModelError("expected_cps: distance must be >= 0 mm")
    source = params.activity_scale * params.c1 * geometric_term(d, params, ops) * angle_factor(alpha, params, ops)
    return source + params.background_scale * params.c2


def detection_geometry(tip_m, axis, source_m, validate=True):
    """Distance (mm) and detection angle (rad, in [0, pi]) of a source seen from the probe tip.

    ``tip_m``, ``axis`` and ``source_m`` are (..., 3) and broadcast together; positions are in
    metres, ``axis`` is the probe's viewing direction (normalised here). The angle is the one
    between the axis and the tip-to-source vector, 0 when the source sits on the tip.
    """
    ops = array_ops(tip_m, axis, source_m)
    tip = ops.asarray(tip_m)
    source = ops.asarray(source_m, like=tip)
    axis = ops.asarray(axis, like=tip)
    if validate:
        for name, value in (("tip_m", tip), ("axis", axis), ("source_m", source)):
            if tuple(value.shape[-1:]) != (3,):
                raise ProbeModelError("detection_geometry: %s must have shape (..., 3), got %s"
                                      % (name, tuple(value.shape)))
            if not ops.all_finite(value):
                raise ProbeModelError("detection_geometry: %s must be finite" % name)
    norm = ops.sqrt(ops.sum(axis * axis, -1))
    if validate and ops.any_true(norm <= 0.0):
        raise ProbeModelError("detection_geometry: the probe axis has zero length")
    unit = axis / norm[..., None]
    v_mm = (source - tip) * 1000.0
    d_mm = ops.sqrt(ops.sum(v_mm * v_mm, -1))
    along = ops.sum(v_mm * unit, -1)
    perp = ops.cross(unit, v_mm)
    across = ops.sqrt(ops.sum(perp * perp, -1))
    alpha = ops.atan2(across, along)  # atan2(0, 0) = 0 in numpy and torch
    return d_mm, alpha


def expected_cps(tip_m, axis, source_m, params=None, validate=True):
    """Expected count rate (cps) for a probe at ``tip_m`` looking along ``axis``."""
    d_mm, alpha = detection_geometry(tip_m, axis, source_m, validate=validate)
    return expected_cps_dist_angle(d_mm, alpha, params, validate=validate)
