"""Phase I: the paper's adaptive grid scanning, batched over N arms.

A round: with the probe tip held in place, the probe visits a G x G grid (G = 5) of pitch/yaw
offsets in [-alpha, alpha] about the round's centre orientation, one grid point per control step,
in a serpentine order (row by row, alternating direction, so consecutive points are neighbours).
The grid of readings is Gaussian-blurred, the probe is reoriented to the blurred peak and its tip
advanced along the new axis (one more step). The next round is centred on that pose with
alpha_{i+1} = gamma alpha_i (floored at alpha_min). Phase I runs at least ``min_rounds`` rounds
and more while the blurred peak lies on the grid's edge, at most ``max_rounds``. A round costs
G^2 + 1 steps, so two rounds of a 5 x 5 grid are 52 steps, as in the paper.

Geometry (documented choices):
- The grid cell (i, j) has pitch = alpha u_i about the centre frame's x axis and yaw = alpha u_j
  about the y axis (u = linspace(-1, 1, G)): R = R_centre Rx(pitch) Ry(yaw); the tip stays where
  the round began. Row i is the pitch index, column j the yaw index.
- All G^2 poses of a round are solved in one batched IK call on the step that starts the round
  (``reset``, or the previous round's reorient step), seeded from the round's centre joints. A pose whose IK fails is an invalid cell: the arm holds its last
  setpoint for that step and the cell is left out of the blur and of the peak.
- The reading of grid point k is the observation taken after the step that commanded it. Raw
  readings are the default (``grid_cps: raw``): the Kalman filter lags by more than a dozen
  steps behind a jump in rate (config/probe.yaml), and the probe jumps between grid points every
  step, so a filtered grid would smear along the serpentine path; the blur is the smoothing the
  paper applies. ``filtered`` is available for comparison.
- Blur: a Gaussian of ``blur_sigma_cells`` grid cells, as a normalised convolution over the
  valid cells: blurred = (W (v m)) / (W m), W_ab = exp(-|a - b|^2 / 2 sigma^2) on cell indices.
  The kernel is thus truncated at the grid's border and renormalised (no padding values are
  invented, a flat grid stays flat, and a rise towards an edge keeps its peak on that edge).
  sigma = 0 disables the blur.
- Peak (``peak_rule: plateau``, default): the valid cells whose blurred value is within a
  tolerance of the maximum tie (``tie_tolerance`` times the grid's spread, or ``tie_noise_sd``
  noise sd of a blurred cell when a noise model is given); the peak is the tied cell nearest the
  tied cells' centroid (then nearest the grid centre). Why: inside the probe's cone atan(2r/l)
  (20.7 deg) the model's rate does not depend on the angle, so several cells read the same up to
  noise and a strict argmax picks among them at random, up to 20 deg off; the middle of the
  flat top is the source direction. ``argmax`` takes the tied cell nearest the grid centre.
  Either way a flat grid keeps the current axis. The edge rule asks whether that peak cell lies
  on the grid's border.
- Advance: invert the probe model on axis at the blurred peak rate to get the distance a source
  of the believed activity would have to be at (``implied_distance_mm``), advance by
  ``advance_fraction`` of it, clipped to [advance_min_mm, advance_max_mm]. If the advanced pose
  has no IK solution, the probe only reorients (the peak cell's joints, tip held).
"""
import math

import torch

from ..config import Field
from .observation import ProbeHistory

#: What to do at the end of a round (``Scanner.command``'s ``round_action``):
#: CONTINUE reorient + advance, next round (alpha * gamma); FINISH reorient + advance, end;
#: HOLD reorient only (tip held), end; TURN reorient only, next round with the same alpha;
#: BACKTRACK return to the best round's peak pose, next round with alpha0.
ACTION_CONTINUE, ACTION_FINISH, ACTION_HOLD, ACTION_TURN, ACTION_BACKTRACK = 0, 1, 2, 3, 4

SCANNER_SCHEMA = {
    "grid_size": Field(int, 5, "points per side of the scanning grid (odd)", low=3, high=15),
    "alpha0_deg": Field(float, 30.0, "half-range alpha of the first round's pitch/yaw grid (deg)", low=0.5, high=60.0),
    "gamma": Field(float, 0.8, "shrink factor of alpha after each round", low=0.05, high=1.0),
    "alpha_min_deg": Field(float, 10.0, "floor on alpha (deg); reached only after 6 rounds", low=0.1, high=60.0),
    "min_rounds": Field(int, 2, "rounds Phase I always runs", low=1, high=100),
    "max_rounds": Field(int, 5, "cap on Phase I rounds while the peak stays on the grid's edge", low=1, high=100),
    "grid_cps": Field(str, "raw", "reading per grid point: raw or (Kalman) filtered", choices=("raw", "filtered")),
    "blur_sigma_cells": Field(float, 1.0, "Gaussian blur sigma in grid cells (0: no blur)", low=0.0, high=10.0),
    "peak_rule": Field(str, "plateau", "argmax, or plateau: the middle of the cells tied within tie_tolerance",
                       choices=("argmax", "plateau")),
    "tie_tolerance": Field(float, 0.1, "blurred values this close (fraction of the grid's spread) tie", low=0.0, high=1.0),
    "tie_noise_sd": Field(float, 3.0, "ties also within this many noise sd of a blurred cell (0: off)",
                          low=0.0, high=100.0),
    "advance_fraction": Field(float, 0.5, "fraction of the implied source distance advanced per round", low=0.0, high=1.0),
    "advance_min_mm": Field(float, 1.0, "smallest advance per round (mm)", low=0.0, high=100.0),
    "advance_max_mm": Field(float, 10.0, "largest advance per round (mm)", low=0.0, high=100.0),
    "ik_max_iters": Field(int, 50, "iterations of the batched IK per pose", low=1, high=1000),
}


class ScannerError(ValueError):
    """A scanner set-up or input that cannot be used."""


def check_scanner_config(section):
    """Cross-key checks the schema cannot express; returns the section."""
    if section["grid_size"] % 2 != 1:
        raise ScannerError("scanner.grid_size must be odd (the grid has a centre cell), got %d" % section["grid_size"])
    if section["max_rounds"] < section["min_rounds"]:
        raise ScannerError("scanner.max_rounds (%d) must be >= min_rounds (%d)"
                           % (section["max_rounds"], section["min_rounds"]))
    if section["advance_max_mm"] < section["advance_min_mm"]:
        raise ScannerError("scanner.advance_max_mm must be >= advance_min_mm")
    return section


def _any(mask):
    """``bool(mask.any())``, in one torch call where the mask has one element (a batch of one)."""
    return bool(mask) if mask.numel() == 1 else bool(mask.any())


def serpentine_order(g):
    """Flat cell indices (row-major) of a g x g grid in serpentine order."""
    order = []
    for i in range(g):
        cols = range(g) if i % 2 == 0 else range(g - 1, -1, -1)
        order.extend(i * g + j for j in cols)
    return order


def blur_matrix(g, sigma, dtype=torch.float64, device="cpu"):
    """(g^2, g^2) Gaussian weights between cells (identity when sigma is 0)."""
    if sigma <= 0:
        return torch.eye(g * g, dtype=dtype, device=device)
    idx = torch.arange(g, dtype=dtype, device=device)
    ii, jj = torch.meshgrid(idx, idx, indexing="ij")
    cells = torch.stack([ii.flatten(), jj.flatten()], -1)
    dist2 = ((cells[:, None, :] - cells[None, :, :]) ** 2).sum(-1)
    return torch.exp(-dist2 / (2.0 * sigma * sigma))


def gaussian_blur(values, valid, weights):
    """Normalised convolution of grids (M, g^2) over their valid cells; invalid-only grids give 0."""
    v = torch.where(valid, values, torch.zeros_like(values))
    m = valid.to(values.dtype)
    num = torch.matmul(v, weights.T)
    den = torch.matmul(m, weights.T)
    return torch.where(den > 0, num / den.clamp_min(1e-300), torch.zeros_like(num))


def implied_distance_mm(cps, params):
    """On-axis distance (mm) at which the probe model gives ``cps`` for the believed activity.

    The inverse of eq. (1) with f = 1: g = (cps - b C2) / (s C1) = (1 - d / sqrt(r^2 + d^2)) / 2,
    so d = r u / sqrt(1 - u^2) with u = 1 - 2 g. Rates at or below the background give a large
    finite distance (g is floored at 1e-12), rates at or above contact give 0.
    """
    scale = params.activity_scale * params.c1
    if scale <= 0:
        raise ScannerError("the probe model has no source term (activity_scale * c1 = 0)")
    g = ((cps - params.background_cps) / scale).clamp(1e-12, 0.5)
    u = 1.0 - 2.0 * g
    return params.r_mm * u / torch.sqrt((1.0 - u * u).clamp_min(1e-300))


def rot_x(angle):
    c, s = torch.cos(angle), torch.sin(angle)
    o, z = torch.ones_like(angle), torch.zeros_like(angle)
    return torch.stack([o, z, z, z, c, -s, z, s, c], -1).reshape(angle.shape + (3, 3))


def rot_y(angle):
    c, s = torch.cos(angle), torch.sin(angle)
    o, z = torch.ones_like(angle), torch.zeros_like(angle)
    return torch.stack([c, z, s, z, o, z, -s, z, c], -1).reshape(angle.shape + (3, 3))


class Scanner:
    """Adaptive grid scanning for N arms; each arm has its own round, alpha, grid index and centre.

    Use ``act(obs)`` for Phase I on its own (the paper's rule decides when it ends), or
    ``observe(obs)`` then ``command(round_action)`` when the caller decides what happens at the
    end of a round (the scan mode continues until its stop rule fires). ``history`` (a
    ``ProbeHistory``) receives every observation of an active arm, the reset one included.
    ``record_rounds`` is how many finished rounds per arm are kept for plots.
    """

    def __init__(self, kinematics, probe_params, n, config, history=None, record_rounds=None, noise=None):
        self.kin = kinematics
        self.params = probe_params
        self.n = int(n)
        self.cfg = check_scanner_config(dict(config))
        self.dtype, self.device = kinematics.dtype, kinematics.device
        g = self.cfg["grid_size"]
        self.g, self.g2 = g, g * g
        self.centre_cell = (self.g2 - 1) // 2
        dev, dt = self.device, self.dtype
        self.history = history if history is not None else ProbeHistory(self.n, 256, dt, dev)
        self.record_rounds = int(record_rounds if record_rounds is not None else self.cfg["max_rounds"])
        self.alpha0 = math.radians(self.cfg["alpha0_deg"])
        self.alpha_min = math.radians(self.cfg["alpha_min_deg"])
        self.order = torch.tensor(serpentine_order(g), dtype=torch.long, device=dev)
        u = torch.linspace(-1.0, 1.0, g, dtype=dt, device=dev)
        ii, jj = torch.meshgrid(torch.arange(g, device=dev), torch.arange(g, device=dev), indexing="ij")
        self._u_pitch = u[ii.flatten()]  # (g2,) grid coordinate of each cell, in units of alpha
        self._u_yaw = u[jj.flatten()]
        c = (g - 1) / 2.0
        self._radius2 = ((ii.flatten() - c) ** 2 + (jj.flatten() - c) ** 2).to(dt)
        self._cell_i, self._cell_j = ii.flatten().to(dt), jj.flatten().to(dt)
        self._edge = (ii.flatten() == 0) | (ii.flatten() == g - 1) | (jj.flatten() == 0) | (jj.flatten() == g - 1)
        self.blur = blur_matrix(g, self.cfg["blur_sigma_cells"], dt, dev)
        # sd of a blurred cell relative to one reading's (independent readings), grid average
        self._blur_noise = float((self.blur.pow(2).sum(-1).sqrt() / self.blur.sum(-1)).mean())
        self.noise = noise
        self._rows = torch.arange(self.n, device=dev)
        self._allocate()

    # -- state --------------------------------------------------------------------------------

    def _allocate(self):
        n, g2, r, dt, dev = self.n, self.g2, self.record_rounds, self.dtype, self.device
        z = lambda *s: torch.zeros(*s, dtype=dt, device=dev)  # noqa: E731
        zl = lambda *s: torch.zeros(*s, dtype=torch.long, device=dev)  # noqa: E731
        zb = lambda *s: torch.zeros(*s, dtype=torch.bool, device=dev)  # noqa: E731
        self.active = zb(n)          # scanning now
        self.finished = zb(n)        # Phase I over for this arm (finish or hold)
        self.started = zb(n)         # reset at least once
        self._all_started = False    # started.all(), once true (it stays true)
        self._minus_one = torch.full((n,), -1, dtype=torch.long, device=dev)
        self.k = zl(n)               # next grid point to command, in visit order; g2 = round end
        self.rounds_done = zl(n)
        self.steps = zl(n)           # act/command calls since reset
        self.alpha = z(n)
        self.centre_pose = z(n, 4, 4)
        self.centre_q = z(n, 6)
        self.grid_q = z(n, g2, 6)
        self.grid_ok = zb(n, g2)
        self.grid_cps = z(n, g2)
        self.grid_filled = zb(n, g2)
        self.pending = torch.full((n,), -1, dtype=torch.long, device=dev)
        self.setpoint = z(n, 6)
        self.ik_failures = zl(n)       # grid poses without an IK solution, since reset
        self.advance_failures = zl(n)  # reorient+advance poses without one (reoriented only)
        # The last finished round (valid where rounds_done > 0).
        self.last_peak_cell = zl(n)
        self.last_on_edge = zb(n)
        self.last_peak_cps = z(n)       # blurred value at the peak
        self.last_peak_axis = z(n, 3)
        self.last_tip = z(n, 3)         # the tip the round was scanned from
        self.last_distance_mm = z(n)    # implied on-axis source distance at the peak rate
        self.last_advance_mm = z(n)
        self.last_empty = zb(n)         # no valid cell
        self.best_cps = torch.full((n,), -float("inf"), dtype=dt, device=dev)  # best blurred peak so far
        self.prev_best_cps = self.best_cps.clone()  # the same before the last finished round
        self.backtracks = zl(n)
        self.finish_step = zl(n)       # the step at which Phase I ended (0: not yet)
        self._best_pose = z(n, 4, 4)
        self._best_q = z(n, 6)
        self._peak_pose = z(n, 4, 4)
        self._peak_q = z(n, 6)
        self._target_pose = z(n, 4, 4)
        # Records of finished rounds, for plots.
        self.rec_values = torch.full((n, r, g2), float("nan"), dtype=dt, device=dev)
        self.rec_blurred = torch.full((n, r, g2), float("nan"), dtype=dt, device=dev)
        self.rec_alpha = z(n, r)
        self.rec_peak = zl(n, r)
        self.rec_tip = z(n, r, 3)
        self.rec_axis = z(n, r, 3)

    def _mask(self, mask):
        if mask is None:
            return torch.ones(self.n, dtype=torch.bool, device=self.device)
        mask = torch.as_tensor(mask, device=self.device) != 0
        if tuple(mask.shape) != (self.n,):
            raise ScannerError("mask must have shape (%d,), got %s" % (self.n, tuple(mask.shape)))
        return mask

    # -- geometry -----------------------------------------------------------------------------

    def grid_rotations(self, alpha):
        """(M, g^2, 3, 3) grid offsets Rx(pitch) Ry(yaw) for half-ranges ``alpha`` (M,) rad."""
        pitch = alpha.unsqueeze(-1) * self._u_pitch
        yaw = alpha.unsqueeze(-1) * self._u_yaw
        return torch.matmul(rot_x(pitch), rot_y(yaw))

    def grid_angles(self, alpha):
        """(pitch, yaw) offsets (M, g^2) in rad of every cell, row-major, for ``alpha`` (M,)."""
        return alpha.unsqueeze(-1) * self._u_pitch, alpha.unsqueeze(-1) * self._u_yaw

    def _solve_grid(self, idx, centre_pose, centre_q, alpha):
        """IK of the g^2 grid poses of arms ``idx`` (one batched call); stores joints and ok."""
        m = idx.shape[0]
        rot = torch.matmul(centre_pose[:, None, :3, :3], self.grid_rotations(alpha))
        target = centre_pose[:, None].expand(m, self.g2, 4, 4).clone()
        target[:, :, :3, :3] = rot
        seed = centre_q[:, None].expand(m, self.g2, 6)
        q, ok = self.kin.ik_probe(target.reshape(-1, 4, 4), seed.reshape(-1, 6),
                                  max_iters=self.cfg["ik_max_iters"])
        ok = ok.reshape(m, self.g2)
        self.grid_q[idx] = q.reshape(m, self.g2, 6)
        self.grid_ok[idx] = ok
        self.grid_cps[idx] = 0.0
        self.grid_filled[idx] = False
        self.centre_pose[idx] = centre_pose
        self.centre_q[idx] = centre_q
        self.alpha[idx] = alpha
        self.k[idx] = 0
        self.pending[idx] = -1
        self.ik_failures[idx] += (~ok).sum(-1)

    # -- episode ------------------------------------------------------------------------------

    def reset(self, obs, mask=None):
        """Start Phase I for the arms in ``mask`` from their observed pose (solves round 1's grid)."""
        mask = self._mask(mask)
        idx = torch.nonzero(mask).flatten()
        if idx.numel() == 0:
            return
        q = torch.as_tensor(obs.q, dtype=self.dtype, device=self.device)[idx]
        centre = self.kin.probe_pose(q)
        alpha = torch.full((idx.shape[0],), self.alpha0, dtype=self.dtype, device=self.device)
        self._solve_grid(idx, centre, q, alpha)
        for name in ("rounds_done", "steps", "ik_failures", "advance_failures", "backtracks", "finish_step"):
            getattr(self, name)[idx] = 0
        self.best_cps[idx] = -float("inf")
        self.prev_best_cps[idx] = -float("inf")
        self.ik_failures[idx] = (~self.grid_ok[idx]).sum(-1)
        self.active[idx] = True
        self.finished[idx] = False
        self.started[idx] = True
        self._all_started = bool(self.started.all())
        self.setpoint[idx] = q
        self.rec_values[idx] = float("nan")
        self.rec_blurred[idx] = float("nan")
        self.history.reset(mask)
        self.history.append(obs.tip, obs.axis, obs.cps_raw, mask)

    def observe(self, obs):
        """Take in one observation; returns (N,) bool: arms whose round is complete now.

        For those arms the round's blur, peak, edge flag and advance are computed here (see the
        ``last_*`` attributes), so the caller can decide on ``round_action`` before ``command``.
        """
        if not (self._all_started or bool(self.started.all())):
            raise ScannerError("Scanner.observe before reset for arm(s) %s"
                               % torch.nonzero(~self.started).flatten().tolist()[:10])
        active = self.active
        self.history.append(obs.tip, obs.axis, obs.cps_raw, active)
        reading = obs.cps_raw if self.cfg["grid_cps"] == "raw" else obs.cps_filtered
        reading = torch.as_tensor(reading, dtype=self.dtype, device=self.device)
        has = active & (self.pending >= 0)
        cell = self.pending.clamp_min(0)
        rows = self._rows
        fill = has & torch.isfinite(reading)  # a non-finite reading leaves the cell invalid
        self.grid_cps[rows, cell] = torch.where(fill, reading, self.grid_cps[rows, cell])
        self.grid_filled[rows, cell] = self.grid_filled[rows, cell] | fill
        self.pending = torch.where(has, self._minus_one, self.pending)
        round_end = active & (self.k >= self.g2)
        if _any(round_end):
            self._finish_round(torch.nonzero(round_end).flatten())
        return round_end

    def _finish_round(self, idx):
        valid = self.grid_ok[idx] & self.grid_filled[idx]
        values = self.grid_cps[idx]
        blurred = gaussian_blur(values, valid, self.blur)
        neg = torch.full_like(blurred, -float("inf"))
        top = torch.where(valid, blurred, neg).max(-1).values
        low = torch.where(valid, blurred, -neg).min(-1).values
        empty = ~valid.any(-1)
        spread = torch.where(empty, torch.zeros_like(top), top - low)
        # (plus a few ulps, so that a flat grid's rounding differences tie too)
        tol = self.cfg["tie_tolerance"] * spread + 1e-12 * top.abs().clamp_max(1e300)
        if self.noise is not None and self.cfg["tie_noise_sd"] > 0:
            sd = torch.sqrt(self.noise.variance(top.clamp_min(0.0)).clamp_min(0.0))
            tol = torch.maximum(tol, self.cfg["tie_noise_sd"] * self._blur_noise * sd)
        cand = valid & (blurred >= (top - tol).unsqueeze(-1))
        if self.cfg["peak_rule"] == "plateau":
            # the candidate cell nearest the candidates' centroid (the middle of a flat top)
            cw = cand.to(blurred.dtype)
            ci = (cw * self._cell_i).sum(-1) / cw.sum(-1).clamp_min(1.0)
            cj = (cw * self._cell_j).sum(-1) / cw.sum(-1).clamp_min(1.0)
            dist2 = (self._cell_i - ci.unsqueeze(-1)) ** 2 + (self._cell_j - cj.unsqueeze(-1)) ** 2
            key = torch.where(cand, dist2 + 1e-6 * self._radius2, torch.full_like(blurred, float("inf")))
        else:
            key = torch.where(cand, self._radius2.expand_as(blurred), torch.full_like(blurred, float("inf")))
        peak = torch.where(empty, torch.full_like(idx, self.centre_cell), key.argmin(-1))
        peak_cps = torch.where(empty, torch.zeros_like(top), blurred.gather(-1, peak[:, None]).squeeze(-1))
        alpha = self.alpha[idx]
        centre = self.centre_pose[idx]
        rot_peak = torch.matmul(centre[:, :3, :3], self.grid_rotations(alpha)[torch.arange(idx.shape[0]), peak])
        peak_pose = centre.clone()
        peak_pose[:, :3, :3] = rot_peak
        peak_q = torch.where(empty.unsqueeze(-1), self.centre_q[idx],
                             self.grid_q[idx, peak])
        axis = rot_peak[:, :, 2]
        dist = implied_distance_mm(peak_cps, self.params)
        adv = (self.cfg["advance_fraction"] * dist).clamp(self.cfg["advance_min_mm"], self.cfg["advance_max_mm"])
        adv = torch.where(empty, torch.zeros_like(adv), adv)
        target = peak_pose.clone()
        target[:, :3, 3] = peak_pose[:, :3, 3] + 1e-3 * adv.unsqueeze(-1) * axis
        # record
        r = self.rounds_done[idx]
        slot_ok = r < self.record_rounds
        if _any(slot_ok):
            ri, rr = idx[slot_ok], r[slot_ok]
            self.rec_values[ri, rr] = torch.where(valid, values, torch.full_like(values, float("nan")))[slot_ok]
            self.rec_blurred[ri, rr] = torch.where(valid, blurred, torch.full_like(values, float("nan")))[slot_ok]
            self.rec_alpha[ri, rr] = alpha[slot_ok]
            self.rec_peak[ri, rr] = peak[slot_ok]
            self.rec_tip[ri, rr] = centre[slot_ok, :3, 3]
            self.rec_axis[ri, rr] = centre[slot_ok, :3, 2]
        self.rounds_done[idx] = r + 1
        # the best round so far (highest blurred peak), for BACKTRACK
        self.prev_best_cps[idx] = self.best_cps[idx]
        better = ~empty & (peak_cps > self.best_cps[idx])
        bi = idx[better]
        self.best_cps[bi] = peak_cps[better]
        self._best_pose[bi] = peak_pose[better]
        self._best_q[bi] = peak_q[better]
        self.last_peak_cell[idx] = peak
        self.last_on_edge[idx] = self._edge[peak] & ~empty
        self.last_peak_cps[idx] = peak_cps
        self.last_peak_axis[idx] = axis
        self.last_tip[idx] = centre[:, :3, 3]
        self.last_distance_mm[idx] = dist
        self.last_advance_mm[idx] = adv
        self.last_empty[idx] = empty
        self._peak_pose[idx] = peak_pose
        self._peak_q[idx] = peak_q
        self._target_pose[idx] = target

    def phase1_action(self, round_end):
        """The paper's rule for arms at a round's end: continue while fewer than ``min_rounds``
        rounds are done or the peak is on the edge (up to ``max_rounds``), else finish."""
        more = (self.rounds_done < self.cfg["min_rounds"]) | \
            (self.last_on_edge & (self.rounds_done < self.cfg["max_rounds"]))
        action = torch.where(more, torch.full_like(self.k, ACTION_CONTINUE), torch.full_like(self.k, ACTION_FINISH))
        return torch.where(round_end, action, torch.full_like(self.k, ACTION_CONTINUE))

    def command(self, round_action=None):
        """The joint setpoints (N, 6) for this step; call after ``observe``.

        Arms on the grid get their next grid point (or hold, for an invalid cell). Arms at a
        round's end act on ``round_action`` (N,) long (default ``phase1_action``):
        ``ACTION_CONTINUE`` reorient + advance and start the next round, ``ACTION_FINISH``
        reorient + advance and end Phase I, ``ACTION_HOLD`` reorient only (tip held) and end,
        ``ACTION_TURN`` reorient only and start the next round with the same alpha,
        ``ACTION_BACKTRACK`` go back to the best round's peak pose and restart with alpha0.
        Inactive arms hold their last setpoint.
        """
        active = self.active
        round_end = active & (self.k >= self.g2)
        if round_action is None:
            round_action = self.phase1_action(round_end)
        on_grid = active & ~round_end
        rows = self._rows
        k = self.k.clamp_max(self.g2 - 1)
        cell = self.order[k]
        ok = self.grid_ok[rows, cell]
        q_grid = self.grid_q[rows, cell]
        move = on_grid & ok
        setpoint = torch.where(move.unsqueeze(-1), q_grid, self.setpoint)
        self.pending = torch.where(on_grid, cell, self.pending)
        self.k = self.k + on_grid.to(self.k.dtype)
        if _any(round_end):
            idx = torch.nonzero(round_end).flatten()
            setpoint[idx] = self._end_round(idx, round_action[idx])
        self.setpoint = setpoint
        self.steps = self.steps + self.started.to(self.steps.dtype)
        return setpoint

    def stop(self, mask):
        """End scanning for the arms in ``mask`` now (they hold their last setpoint; not
        ``finished``: Phase I did not complete)."""
        self.active &= ~self._mask(mask)

    def act(self, obs):
        """Phase I on its own: ``observe`` then ``command`` with the paper's rule."""
        self.observe(obs)
        return self.command()

    def _end_round(self, idx, action):
        q = self._peak_q[idx].clone()
        centre_pose = self._peak_pose[idx].clone()
        advance = (action == ACTION_CONTINUE) | (action == ACTION_FINISH)
        go = torch.nonzero(advance).flatten()
        if go.numel():
            gi = idx[go]
            q_adv, ok = self.kin.ik_probe(self._target_pose[gi], self._peak_q[gi],
                                          max_iters=self.cfg["ik_max_iters"])
            q[go] = torch.where(ok.unsqueeze(-1), q_adv, q[go])
            centre_pose[go] = torch.where(ok[:, None, None], self._target_pose[gi], centre_pose[go])
            self.advance_failures[gi] += (~ok).to(self.advance_failures.dtype)
            self.last_advance_mm[gi] = torch.where(ok, self.last_advance_mm[gi], torch.zeros_like(self.last_advance_mm[gi]))
        self.last_advance_mm[idx] = torch.where(advance, self.last_advance_mm[idx], torch.zeros_like(self.last_advance_mm[idx]))
        back = action == ACTION_BACKTRACK
        if _any(back):
            bi = torch.nonzero(back).flatten()
            q[bi] = self._best_q[idx[bi]]
            centre_pose[bi] = self._best_pose[idx[bi]]
            self.backtracks[idx[bi]] += 1
        cont = (action == ACTION_CONTINUE) | (action == ACTION_TURN) | back
        stop = idx[~cont]
        self.active[stop] = False
        self.finished[stop] = True
        self.k[stop] = self.g2
        self.finish_step[stop] = self.steps[stop] + 1
        ci = torch.nonzero(cont).flatten()
        if ci.numel():
            alpha = self.alpha[idx[ci]]
            shrink = action[ci] == ACTION_CONTINUE
            alpha = torch.where(shrink, (alpha * self.cfg["gamma"]).clamp_min(min(self.alpha_min, self.alpha0)), alpha)
            alpha = torch.where(back[ci], torch.full_like(alpha, self.alpha0), alpha)
            self._solve_grid(idx[ci], centre_pose[ci], q[ci], alpha)
        return q

    # -- for plots ----------------------------------------------------------------------------

    def rounds(self, arm):
        """The finished, recorded rounds of one arm as a list of dicts (numpy, for plots/RViz):
        alpha (rad), pitch/yaw (g, g) offsets (rad), values and blurred (g, g) (NaN where a cell
        is invalid), peak (i, j), tip (3,) and axis (3,) of the round's centre."""
        out = []
        count = min(int(self.rounds_done[arm]), self.record_rounds)
        for r in range(count):
            alpha = self.rec_alpha[arm, r:r + 1]
            pitch, yaw = self.grid_angles(alpha)
            peak = int(self.rec_peak[arm, r])
            out.append({
                "alpha": float(alpha[0]),
                "pitch": pitch.reshape(self.g, self.g).cpu().numpy(),
                "yaw": yaw.reshape(self.g, self.g).cpu().numpy(),
                "values": self.rec_values[arm, r].reshape(self.g, self.g).cpu().numpy(),
                "blurred": self.rec_blurred[arm, r].reshape(self.g, self.g).cpu().numpy(),
                "peak": (peak // self.g, peak % self.g),
                "tip": self.rec_tip[arm, r].cpu().numpy(),
                "axis": self.rec_axis[arm, r].cpu().numpy(),
            })
        return out
