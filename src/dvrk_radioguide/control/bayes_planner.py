"""Where to put the probe next: candidate poses scored by expected information per second.

For each arm the planner draws source hypotheses from the posterior (``targets``, more for a wide
prior: a wider region needs more directions to look in) and builds, for each, candidate probe
poses that point at it: from where the tip is (look only), and at each of the ``standoffs_mm``
short of it on the line from the tip (the tip moving at most ``max_travel_mm`` that way) and on
the line from the remote centre of motion (down the shaft).
For a draw that no line from the tip can look at (beside and above the tip: the wrist cannot turn
the probe up at it), also the points short of it on the line from each anchor, a point
``anchor_heights_mm`` above the start tip against the start axis: an oblique look from above the
start face, where down the shaft sees only a thin column under the draw. The tip drawn back along
the shaft (``retreat_mm``), the current pose and the last goal are candidates too.

Score of a candidate c: the expected information of the readings of a horizon ``horizon_s``
taken at c about the source (position and activity), divided by horizon + travel time. The
information is the pairwise lower bound of Kolchinsky and Tracey (2017) on the mutual information
between the source and the reading, over the posterior's particles theta_i with their weights w_i:

    I(c) >= -sum_i w_i log( sum_j w_j exp(-D_B(y | theta_i, c ; y | theta_j, c)) )

with D_B the Bhattacharyya distance between the reading's distributions under two particles:
(sqrt(mu_i) - sqrt(mu_j))^2 / 2 for Poisson counts of means mu = lam tau, and the Gaussian
formula for the paper-like noise (n readings of variance v(lam) averaged). Why this bound: it
needs no truncation of the count sum (near the source a horizon holds hundreds of counts), it
is at most the particles' entropy and it is a true lower bound for any mixture (so a few particles
with a huge rate do not inflate a pose's value beyond the entropy they stand for, as a
variance-based score would). D_B is (s_i - s_j)^2 / 2 in a one-dimensional coordinate s of the
reading, so the particles are binned on s and the double sum costs O(P + bins^2).

Optionally (``detect_radius_mm`` > 0, off as shipped) a wide posterior's looks are scored instead
by detection: how well the horizon's readings tell the source from the background alone,
sum_i w_i (1 - exp(-D_B(particle i ; background))) (one minus the Bhattacharyya coefficient, a
lower bound on the total variation between the two readings' laws). It values a look by the mass
it can find rather than by how finely it splits that mass (``detection``; docs/results_poisson.md,
"The eleventh pass").

Travel time: the tip's way at ``tip_speed_mm_s`` and the axis turn at ``turn_speed_deg_s``, in
whole control cycles. Candidates the arm cannot take are left out by a cheap kinematic check:
the wrist point (the tip less the wrist-to-tip length along the axis) must lie within the
insertion range from the remote centre of motion (the PSM base origin), the outer yaw and pitch
it implies within their limits, the axis within ``max_wrist_deg`` of the shaft, and the tip in
the safety box. The motion itself is damped least squares on the arm's Jacobian (``bayes_mode``),
and the safety envelope remains the last gate.
"""
import math

import torch

from ..robot import psm_model
from ..config import Field

BAYES_PLANNER_SCHEMA = {
    "targets": Field(int, 8, "posterior draws candidate poses are built around (at least)", low=1, high=256),
    # A wider prior needs more directions to look in: the draws grow with its cross-section,
    # targets x (sigma / targets_sigma_mm)^2 (never fewer than targets, at most 256).
    "targets_sigma_mm": Field(float, 0.0, "prior sigma at which the draws start to grow as sigma^2 "
                              "(mm; 0: always targets)", low=0.0, high=1000.0),
    "standoffs_mm": Field(list, [30.0, 15.0, 6.0], "candidate tips this far short of a draw (mm)", low=0.0),
    "max_travel_mm": Field(float, 60.0, "a candidate tip on the line from the tip is at most this far from "
                           "the current tip (mm)", low=1.0, high=500.0),
    # Sources just under the start face beside the start are the ones the searcher found least:
    # from a tip at or below the face only the shaft line looks at them (docs/results_poisson.md).
    "anchor_heights_mm": Field(list, [], "for draws no line from the tip can look at, candidates also on the "
                               "line from the start tip raised this far against the start axis (mm; []: none)",
                               low=0.0, high=200.0),
    "retreat_mm": Field(list, [20.0, 40.0], "candidates with the tip drawn back this far along the shaft, the "
                        "wrist straight (mm)", low=0.0),
    "mi_bins": Field(int, 128, "bins of the reading coordinate in the information bound", low=8, high=4096),
    "horizon_s": Field(float, 2.0, "readings of this long a dwell are scored at a candidate (s)", low=0.01,
                       high=100.0),
    "tip_speed_mm_s": Field(float, 120.0, "tip speed the travel time assumes (mm/s)", low=1.0, high=1000.0),
    "turn_speed_deg_s": Field(float, 400.0, "axis turn rate the travel time assumes (deg/s)", low=1.0,
                              high=10000.0),
    # Readings go on while the arm travels, so travel is not all lost time: it counts this much.
    "travel_weight": Field(float, 1.0, "share of the travel time that counts as time without information",
                           low=0.0, high=1.0),
    # Search, then localise: while an arm's 95 % radius is above this, a look is scored by how well
    # it tells the source from the background (search theory's detection function) rather than by
    # its information; 0: always by its information.
    "detect_radius_mm": Field(float, 0.0, "95 % radius above which looks are scored by detection per second "
                              "(mm; 0: never)", low=0.0, high=10000.0),
    "keep_bonus": Field(float, 0.15, "the last goal's score counts this much more (against dithering)",
                        low=0.0, high=10.0),
    "max_wrist_deg": Field(float, 70.0, "a candidate axis at most this far from the shaft (deg)", low=1.0,
                           high=89.0),
    "joint_margin_rad": Field(float, 0.05, "outer yaw/pitch kept this far inside their limits (rad)", low=0.0,
                              high=0.5),
    "insertion_margin_m": Field(float, 0.005, "insertion kept this far inside its limits (m)", low=0.0, high=0.05),
    "box_margin_mm": Field(float, 5.0, "candidate tips kept this far inside the safety box (mm)", low=0.0,
                           high=100.0),
}


def bhattacharyya_mi(coord, weights, bins=128):
    """Pairwise lower bound (nats) on the information of a reading, over weighted particles.

    ``coord`` (k, C, P) > 0: each particle's reading in a coordinate where the Bhattacharyya
    distance between two particles' reading distributions is (s_i - s_j)^2 / 2 (Poisson counts of
    mean mu: s = sqrt(mu); a Gaussian of variance v(lam) over n readings: s = sqrt(n) / 2 int
    dlam / sqrt(v)); ``weights`` (k, P) sum to 1. Returns (k, C): -sum_i w_i log sum_j w_j
    exp(-D_ij) (Kolchinsky and Tracey 2017). The particles are binned on log s, ``bins`` bins per
    arm spanning its candidates' range, so it costs O(P + bins^2) per candidate, not O(P^2), and
    the bins are narrow (in s) where s is small: far from the source every particle reads about
    the background, and the small differences between them are what a look there is worth.
    """
    k, c, p = coord.shape
    z = torch.log(coord.clamp_min(1e-12))
    lo = z.amin(dim=(1, 2), keepdim=True)
    hi = z.amax(dim=(1, 2), keepdim=True)
    width = ((hi - lo) / (bins - 1)).clamp_min(1e-6)
    b = ((z - lo) / width).round().long().clamp(0, bins - 1)
    w = torch.zeros(k, c, bins, dtype=coord.dtype, device=coord.device)
    w.scatter_add_(-1, b, weights[:, None, :].expand(k, c, p))
    grid = torch.arange(bins, dtype=coord.dtype, device=coord.device)
    centre = torch.exp(lo.reshape(k, 1) + width.reshape(k, 1) * grid)   # (k, bins), in s
    diff = centre[:, :, None] - centre[:, None, :]
    kernel = torch.exp(-0.5 * diff * diff)                               # (k, bins, bins)
    dens = torch.matmul(w, kernel)                                       # (k, C, bins)
    # empty bins far from every particle have a density that underflows to 0: they weigh nothing
    tiny = torch.finfo(coord.dtype).tiny
    return -torch.where(w > 0, w * torch.log(dens.clamp_min(tiny)), torch.zeros_like(w)).sum(-1)


def across(v):
    """A vector (..., 3) perpendicular to each of v (..., 3) (not normalised): v crossed with x,
    or with y where v is within 26 deg of x."""
    ex = torch.tensor([1.0, 0.0, 0.0], dtype=v.dtype, device=v.device)
    ey = torch.tensor([0.0, 1.0, 0.0], dtype=v.dtype, device=v.device)
    return torch.cross(v, torch.where(v[..., :1].abs() < 0.9, ex, ey), dim=-1)


def _rotate_towards(axis, goal, max_angle):
    """Unit axes turned from ``axis`` towards ``goal`` (both (k, 3) unit) by at most max_angle (rad)."""
    cos = (axis * goal).sum(-1).clamp(-1.0, 1.0)
    angle = torch.acos(cos)
    perp = goal - cos[:, None] * axis
    pn = perp.norm(dim=-1, keepdim=True)
    # opposite axes: turn about any perpendicular
    alt = across(axis)
    perp = torch.where(pn > 1e-9, perp / pn.clamp_min(1e-300), alt / alt.norm(dim=-1, keepdim=True))
    step = torch.minimum(angle, torch.full_like(angle, max_angle))
    out = torch.cos(step)[:, None] * axis + torch.sin(step)[:, None] * perp
    return out / out.norm(dim=-1, keepdim=True)


class ArmReach:
    """The cheap kinematic check of candidate probe poses (see the module docstring)."""

    def __init__(self, kinematics, cfg):
        dt, dev = kinematics.dtype, kinematics.device
        q0 = torch.zeros(1, 6, dtype=dt, device=dev)
        q0[0, 2] = 0.08
        _, before = kinematics._chain(q0)
        tip, _ = kinematics.probe_tip_axis(q0)
        wrist = before[4][0, :3, 3]
        self.wrist_to_tip = float((tip[0] - wrist).norm())
        # distance of the wrist point from the RCM at zero insertion
        self.wrist0 = float(wrist.norm()) - 0.08
        self.ins_lo = psm_model.JOINT_LOWER[2] + cfg["insertion_margin_m"]
        self.ins_hi = psm_model.JOINT_UPPER[2] - cfg["insertion_margin_m"]
        m = cfg["joint_margin_rad"]
        self.yaw_max = psm_model.JOINT_UPPER[0] - m
        self.pitch_max = psm_model.JOINT_UPPER[1] - m
        self.cos_wrist = math.cos(math.radians(cfg["max_wrist_deg"]))

    def ok(self, tip, axis):
        """(...) bool for tips (..., 3) m and unit axes (..., 3)."""
        w = tip - self.wrist_to_tip * axis
        wn = w.norm(dim=-1)
        ins = wn - self.wrist0
        shaft = w / wn.clamp_min(1e-12)[..., None]
        yaw = torch.atan2(shaft[..., 0], -shaft[..., 2])
        pitch = torch.asin((-shaft[..., 1]).clamp(-1.0, 1.0))
        return (ins >= self.ins_lo) & (ins <= self.ins_hi) & (yaw.abs() <= self.yaw_max) \
            & (pitch.abs() <= self.pitch_max) & ((shaft * axis).sum(-1) >= self.cos_wrist) & (shaft[..., 2] < 0)


class BayesPlanner:
    """Chooses a goal pose (tip, axis) per arm from the posterior (``BayesPosterior``)."""

    def __init__(self, kinematics, posterior, noise, cfg, control_period_s=0.1, box=None, anchors=None):
        self.kin = kinematics
        self.post = posterior
        self.cfg = dict(cfg)
        self.reach = ArmReach(kinematics, self.cfg)
        self.poisson = noise.kind == "poisson"
        self.dwell = float(noise.dwell_s)
        self.sigma_abs2 = float(noise.sigma_abs) ** 2
        self.sigma_rel2 = float(noise.sigma_rel) ** 2
        self.dt = float(control_period_s)
        self.box = box  # callable tip (k, ..., 3) m, idx -> bool, or None
        self.anchors = anchors  # callable idx -> (k, A, 3) m (the anchor points), or None

    def draws(self, idx):
        """How many posterior draws the candidates of arms idx are built around: one number for
        the batch, set by its widest prior."""
        n, ref = self.cfg["targets"], self.cfg["targets_sigma_mm"]
        if ref <= 0.0:
            return n
        sigma = float(self.post.prior_sd(idx).max())
        return int(min(256, max(n, round(n * (sigma / ref) ** 2))))

    def _coord(self, lam, horizon_s):
        """The reading coordinate s of rates lam (see ``bhattacharyya_mi``) for a horizon."""
        if self.poisson:
            return torch.sqrt(lam * horizon_s)
        n = max(1.0, horizon_s / self.dt)
        a, r = math.sqrt(self.sigma_abs2), math.sqrt(self.sigma_rel2)
        # int dlam / sqrt(a^2 + r^2 lam^2) = asinh(r lam / a) / r (lam / a when r = 0)
        g = torch.asinh(r * lam / a) / r if r > 0 and a > 0 else (lam / a if a > 0 else torch.log(lam) / r)
        return 0.5 * math.sqrt(n) * g

    def _particles_at(self, idx, tip_mm, axis):
        """Each particle's rate (k, C, P) at candidate poses and the weights (k, P)."""
        cd = self.post.compute_dtype
        theta = self.post.theta[idx].to(cd)
        w = self.post.weights(idx).to(cd)
        unit = self.post.unit.pairs(theta[..., :3], tip_mm.to(cd), axis.to(cd)).transpose(1, 2)  # (k, C, P)
        return torch.exp(theta[..., 3])[:, None] * unit + self.post.background, w

    def information(self, idx, tip_mm, axis, horizon_s):
        """Lower bound (k, C) on the information of a horizon's readings at candidate poses
        tip_mm (k, C, 3), axis (k, C, 3), over all particles of arms idx with their weights."""
        lam, w = self._particles_at(idx, tip_mm, axis)
        return bhattacharyya_mi(self._coord(lam, horizon_s), w, self.cfg["mi_bins"]).to(self.post.dtype)

    def detection(self, idx, tip_mm, axis, horizon_s):
        """Detection (k, C): how well a horizon's readings at the candidate poses tell the source from
        the background alone, sum_i w_i (1 - exp(-D_B(particle i ; background))) (one minus the
        Bhattacharyya coefficient: a lower bound on the total variation between the two laws).

        For Poisson counts D_B = horizon (sqrt(lam_i) - sqrt(b))^2 / 2 grows linearly with the dwell,
        so this is the exponential detection function of search theory: for a stationary target,
        spending effort where it raises the probability of detection most is uniformly optimal
        when effort moves freely (Stone, Theory of Optimal Search); the arm's travel is what breaks
        that here. It values a look by the mass it can find, not by how finely it splits that mass,
        which the information bound also pays for."""
        lam, w = self._particles_at(idx, tip_mm, axis)
        bg = torch.full_like(lam[..., :1], self.post.background)
        d = self._coord(lam, horizon_s) - self._coord(bg, horizon_s)
        return (w[:, None] * -torch.expm1(-0.5 * d * d)).sum(-1).to(self.post.dtype)

    def look_value(self, idx, tip_mm, axis, horizon_s, r95=None):
        """The planner's value (k, C) of a horizon's readings at candidate poses: detection while
        an arm's 95 % radius (``r95`` (k,) mm where the caller has it) exceeds
        ``detect_radius_mm``, information otherwise."""
        limit = self.cfg["detect_radius_mm"]
        if limit <= 0.0:
            return self.information(idx, tip_mm, axis, horizon_s)
        searching = (self.post.radius(0.95, idx) if r95 is None else r95) > limit
        if bool(searching.all()):
            return self.detection(idx, tip_mm, axis, horizon_s)
        value = self.information(idx, tip_mm, axis, horizon_s)
        if bool(searching.any()):
            s = torch.nonzero(searching).flatten()
            value[s] = self.detection(idx[s], tip_mm[s], axis[s], horizon_s)
        return value

    def candidates(self, tip, axis, targets, keep_tip, keep_axis, anchors=None):
        """Candidate tips (k, C, 3) m and axes (k, C, 3), last two: stay and keep the last goal.

        Per target x: look at it from here; and for each standoff s, the points s short of it on
        two lines: from the tip (straight at it; a point farther than ``max_travel_mm`` is
        replaced by the point that far on the way to it) and from the remote centre of motion
        (looking down the shaft, the wrist straight: reachable where the tip is not, so never cut
        short: cut short, it would have to look back up at x from below). Each of these
        candidates' axis points at x from the candidate tip. Besides, the tip drawn back along
        the shaft by each of ``retreat_mm``, the wrist straight: the way out of a pose from which
        every source hypothesis needs more wrist than the arm has (the source above the tip).
        ``anchors`` (k, A, 3) m or None: per anchor and standoff, the point s short of x on the
        line from the anchor, after the lines above and before the retreats (``plan`` keeps them
        only for draws the lines from the tip cannot look at).
        """
        k, t = targets.shape[0], targets.shape[1]
        x = 1e-3 * targets[..., :3]                         # (k, T, 3) m
        rel = x - tip[:, None]
        u_tip = rel / rel.norm(dim=-1, keepdim=True).clamp_min(1e-9)
        u_rcm = x / x.norm(dim=-1, keepdim=True).clamp_min(1e-9)
        tips = [tip[:, None].expand(k, t, 3)]
        cap = 1e-3 * self.cfg["max_travel_mm"]
        for s in self.cfg["standoffs_mm"]:
            way = x - 1e-3 * s * u_tip - tip[:, None]
            length = way.norm(dim=-1, keepdim=True)
            tips.append(tip[:, None] + way * (cap / length.clamp_min(1e-12)).clamp_max(1.0))
            tips.append(x - 1e-3 * s * u_rcm)
        if anchors is not None:
            for a in range(anchors.shape[1]):
                rel_a = x - anchors[:, a][:, None]
                u_a = rel_a / rel_a.norm(dim=-1, keepdim=True).clamp_min(1e-9)
                for s in self.cfg["standoffs_mm"]:
                    tips.append(x - 1e-3 * s * u_a)
        c_tip = torch.cat(tips, 1)
        xx = x.repeat(1, len(tips), 1)
        look = xx - c_tip
        ln = look.norm(dim=-1, keepdim=True)
        fallback = u_rcm.repeat(1, len(tips), 1)
        c_axis = torch.where(ln > 1e-4, look / ln.clamp_min(1e-12), fallback)
        shaft = tip / tip.norm(dim=-1, keepdim=True).clamp_min(1e-9)
        back = [tip - 1e-3 * r * shaft for r in self.cfg["retreat_mm"]]
        c_tip = torch.cat([c_tip] + [b[:, None] for b in back] + [tip[:, None], keep_tip[:, None]], 1)
        c_axis = torch.cat([c_axis] + [shaft[:, None]] * len(back) + [axis[:, None], keep_axis[:, None]], 1)
        return c_tip, c_axis

    def usable(self, idx, c_tip, c_axis, draws, anchors=0):
        """(k, C) bool: which candidates (``candidates``' order, for ``draws`` draws and ``anchors``
        anchors) the plan may choose: those the arm can take inside the box; of the anchor lines
        only those of draws that no line from the tip can look at; staying, always."""
        ok = self.reach.ok(c_tip, c_axis)
        if self.box is not None:
            ok = ok & self.box(c_tip, idx)
        if anchors:
            # Kept for every draw, the looks from above the face found fewer sources at activity 1,
            # 70 mm, and two false declarations (docs/results_poisson.md, "The fourteenth pass").
            ns = len(self.cfg["standoffs_mm"])
            k = ok.shape[0]
            lines = ok[:, :(1 + 2 * ns) * draws].reshape(k, 1 + 2 * ns, draws)  # look, then (tip, shaft) per standoff
            from_tip = lines[:, 0] | lines[:, 1::2].any(1)                      # (k, draws)
            first, n = (1 + 2 * ns) * draws, anchors * ns
            ok[:, first:first + n * draws] &= ~from_tip.repeat(1, n)
        ok[:, -2] = True  # staying where the arm is is always possible
        return ok

    def plan(self, idx, tip, axis, keep_tip, keep_axis, r95=None):
        """Goal tip (k, 3) m, axis (k, 3) and its score for arms idx at tip, axis (k, 3); ``r95``
        (k,): their posteriors' 95 % radii (mm), if the caller has them."""
        cfg = self.cfg
        targets = self.post.sample(self.draws(idx), idx)
        anchors = self.anchors(idx) if self.anchors is not None and cfg["anchor_heights_mm"] else None
        c_tip, c_axis = self.candidates(tip, axis, targets, keep_tip, keep_axis, anchors)
        info = self.look_value(idx, 1e3 * c_tip, c_axis, cfg["horizon_s"], r95)
        move = (c_tip - tip[:, None]).norm(dim=-1) * 1e3 / cfg["tip_speed_mm_s"]
        turn = torch.acos((c_axis * axis[:, None]).sum(-1).clamp(-1.0, 1.0)) / math.radians(cfg["turn_speed_deg_s"])
        travel = torch.ceil(torch.maximum(move, turn) / self.dt - 1e-9) * self.dt
        score = info / (cfg["horizon_s"] + cfg["travel_weight"] * travel)
        score[:, -1] = score[:, -1] * (1.0 + cfg["keep_bonus"])
        ok = self.usable(idx, c_tip, c_axis, targets.shape[1], 0 if anchors is None else anchors.shape[1])
        score = torch.where(ok, score, torch.full_like(score, -math.inf))
        # (a NaN score would win an argmax: none is expected, but it must never pick a pose)
        score = torch.nan_to_num(score, nan=-math.inf)
        best = score.argmax(-1)
        rows = torch.arange(idx.shape[0], device=idx.device)
        return c_tip[rows, best], c_axis[rows, best], score[rows, best]
