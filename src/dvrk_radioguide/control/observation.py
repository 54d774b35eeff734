"""The robot side of a control cycle: raw joints and a raw CPS reading in, an ``Observation`` out.

The simulator and the robot node both produce only what the real arm gives (measured joint
positions) and what the probe gives (a raw count rate). ``ObservationBuilder`` turns these into
the controller's ``Observation`` with the same arithmetic in both places: the probe tip and axis
by batched forward kinematics, the joint velocity by a finite difference over the control period,
the CPS through the batched Kalman filter, and a per-arm step counter.

``ProbeHistory`` keeps what the angle module fits: per arm, the last ``capacity`` probe poses and
raw readings (a ring buffer; the order of samples does not matter to a fit).
"""
import torch

from .controller import Observation


class ObservationError(ValueError):
    """Joint or probe data that cannot make an observation (wrong shape, not finite, no reset)."""


def _batch(value, tail, what, n, dtype, device):
    tensor = torch.as_tensor(value, dtype=dtype, device=device)
    shape = (n,) + tuple(tail)
    if tuple(tensor.shape) != shape:
        raise ObservationError("%s must have shape %s, got %s" % (what, shape, tuple(tensor.shape)))
    return tensor


def _mask(mask, n, device):
    if mask is None:
        return torch.ones(n, dtype=torch.bool, device=device)
    mask = torch.as_tensor(mask, device=device) != 0
    if tuple(mask.shape) != (n,):
        raise ObservationError("mask must have shape (%d,), got %s" % (n, tuple(mask.shape)))
    return mask


class ObservationBuilder:
    """Builds ``Observation``s for N arms from measured joints (N, 6) and raw CPS (N,).

    ``kinematics`` is a ``BatchedPsmKinematics`` (its dtype and device are used throughout),
    ``kalman`` a ``BatchedCpsKalman`` for the same N streams, ``dt`` the control period (s) that
    the joint-velocity finite difference divides by. ``validate`` checks that readings are finite
    (a device sync on CUDA; the kinematics checks the joints itself).
    """

    def __init__(self, kinematics, kalman, dt=0.1, validate=True):
        if not (isinstance(dt, (int, float)) and not isinstance(dt, bool) and dt > 0):
            raise ObservationError("dt must be a number > 0 s, got %r" % (dt,))
        self.kinematics = kinematics
        self.kalman = kalman
        self.n = int(kalman.n)
        self.dt = float(dt)
        self.validate = bool(validate)
        self.dtype, self.device = kinematics.dtype, kinematics.device
        self._q = None
        self._last = None

    def _inputs(self, q, cps_raw):
        q = _batch(q, (6,), "q_measured", self.n, self.dtype, self.device)
        cps = _batch(cps_raw, (), "cps_raw", self.n, self.dtype, self.device)
        if self.validate and not bool(torch.isfinite(cps).all()):
            bad = torch.nonzero(~torch.isfinite(cps)).flatten().tolist()
            raise ObservationError("cps_raw is not finite for arm(s) %s" % bad[:10])
        return q, cps

    def _extra(self, counts, dwell_s):
        """The optional per-reading counts and dwell (N,) as tensors (None stays None)."""
        return tuple(None if v is None else _batch(v, (), what, self.n, self.dtype, self.device)
                     for v, what in ((counts, "counts"), (dwell_s, "dwell_s")))

    def reset(self, q, cps_raw, mask=None, counts=None, dwell_s=None):
        """Start episodes for the arms in ``mask`` (all when None); returns their first Observation.

        Reset arms get step 0, qd 0 and a filter restarted at their reading. The other rows of
        the returned Observation repeat the last one built (or this data when there is none).
        ``counts`` and ``dwell_s`` (N,), optional, are passed on with the reading (whole rows).
        """
        q, cps = self._inputs(q, cps_raw)
        counts, dwell_s = self._extra(counts, dwell_s)
        mask = _mask(mask, self.n, self.device)
        tip, axis = self.kinematics.probe_tip_axis(q)
        self.kalman.reset(mask=mask, x0=cps)
        if self._last is None:
            self._q = q.clone()
            self._last = Observation(q, torch.zeros_like(q), tip, axis, cps, cps.clone(),
                                     torch.zeros(self.n, dtype=torch.long, device=self.device), counts, dwell_s)
            return self._last
        m1, m3, m6 = mask, mask.unsqueeze(-1), mask.unsqueeze(-1)
        last = self._last
        self._q = torch.where(m6, q, self._q)
        obs = Observation(
            torch.where(m6, q, last.q), torch.where(m6, torch.zeros_like(q), last.qd),
            torch.where(m3, tip, last.tip), torch.where(m3, axis, last.axis),
            torch.where(m1, cps, last.cps_raw), torch.where(m1, cps, last.cps_filtered),
            torch.where(m1, torch.zeros_like(last.step), last.step), counts, dwell_s)
        self._last = obs
        return obs

    def build(self, q_measured, cps_raw, counts=None, dwell_s=None):
        """One control cycle: the Observation of every arm (step counters advance by one);
        ``counts`` and ``dwell_s`` (N,), optional, are passed on with the reading."""
        if self._last is None:
            raise ObservationError("ObservationBuilder.build called before reset")
        q, cps = self._inputs(q_measured, cps_raw)
        counts, dwell_s = self._extra(counts, dwell_s)
        tip, axis = self.kinematics.probe_tip_axis(q)
        qd = (q - self._q) / self.dt
        filtered = torch.as_tensor(self.kalman.update(cps, check=False), dtype=self.dtype, device=self.device)
        self._q = q
        obs = Observation(q, qd, tip, axis, cps, filtered, self._last.step + 1, counts, dwell_s)
        self._last = obs
        return obs

    @property
    def last(self):
        """The last Observation returned (None before the first reset)."""
        return self._last


class ProbeHistory:
    """The last ``capacity`` (tip, axis, raw CPS) samples of N arms, a ring buffer per arm.

    ``tip`` (N, H, 3) m, ``axis`` (N, H, 3), ``cps`` (N, H), ``valid`` (N, H) bool (a slot holds
    a finite sample), ``count`` (N,) samples appended since the arm's reset (may exceed H).
    Non-finite samples are stored as invalid (zeros), so a fit never sees a NaN.
    """

    def __init__(self, n, capacity, dtype=torch.float64, device="cpu"):
        if isinstance(n, bool) or not isinstance(n, int) or n < 1:
            raise ObservationError("ProbeHistory needs n >= 1 arms, got %r" % (n,))
        if isinstance(capacity, bool) or not isinstance(capacity, int) or capacity < 1:
            raise ObservationError("ProbeHistory capacity must be an integer >= 1, got %r" % (capacity,))
        self.n, self.capacity = n, capacity
        self.dtype, self.device = dtype, torch.device(device)
        self.tip = torch.zeros(n, capacity, 3, dtype=dtype, device=self.device)
        self.axis = torch.zeros(n, capacity, 3, dtype=dtype, device=self.device)
        self.cps = torch.zeros(n, capacity, dtype=dtype, device=self.device)
        self.valid = torch.zeros(n, capacity, dtype=torch.bool, device=self.device)
        self.count = torch.zeros(n, dtype=torch.long, device=self.device)
        self._rows = torch.arange(n, device=self.device)

    def reset(self, mask=None):
        """Forget the samples of the arms in ``mask`` (all when None)."""
        mask = _mask(mask, self.n, self.device)
        self.valid &= ~mask.unsqueeze(-1)
        self.count = torch.where(mask, torch.zeros_like(self.count), self.count)

    def append(self, tip, axis, cps, mask=None):
        """Add one sample per arm where ``mask`` (N,) is true (all when None)."""
        tip = _batch(tip, (3,), "tip", self.n, self.dtype, self.device)
        axis = _batch(axis, (3,), "axis", self.n, self.dtype, self.device)
        cps = _batch(cps, (), "cps", self.n, self.dtype, self.device)
        mask = _mask(mask, self.n, self.device)
        finite = torch.isfinite(cps) & torch.isfinite(tip).all(-1) & torch.isfinite(axis).all(-1)
        slot = self.count % self.capacity
        rows, cols = self._rows, slot
        keep3 = mask.unsqueeze(-1)
        zero = torch.zeros((), dtype=self.dtype, device=self.device)
        f3 = finite.unsqueeze(-1)
        self.tip[rows, cols] = torch.where(keep3, torch.where(f3, tip, zero), self.tip[rows, cols])
        self.axis[rows, cols] = torch.where(keep3, torch.where(f3, axis, zero), self.axis[rows, cols])
        self.cps[rows, cols] = torch.where(mask, torch.where(finite, cps, zero), self.cps[rows, cols])
        self.valid[rows, cols] = torch.where(mask, finite, self.valid[rows, cols])
        self.count = self.count + mask.to(self.count.dtype)

    def n_valid(self):
        """Number of usable samples per arm (N,)."""
        return self.valid.sum(-1)

    def select(self, index):
        """(tip, axis, cps, valid) of the arms ``index`` (a long tensor), for a fit on a subset."""
        return self.tip[index], self.axis[index], self.cps[index], self.valid[index]
