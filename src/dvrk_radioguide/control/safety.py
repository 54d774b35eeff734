"""The safety envelope: the one filter every joint command passes through before it reaches the arm.

Given the arm's current joints and a commanded setpoint, ``SafetyEnvelope.filter`` returns a
setpoint that is guaranteed to be

- finite, and within the joint limits shrunk by a margin (an arm inside the margin band is
  clipped back inward; one beyond the limits themselves is refused);
- at most ``max_joint_step`` away from the current joints, per joint, per control cycle;
- such that the probe tip moves at most ``max_tip_speed`` times the cycle time;
- with the probe tip inside a box around the start pose (once a box is set),

or it refuses: it returns ``None`` with the reason, and the caller sends nothing (the arm holds).
Commands are clipped (joint limits, step size) or shortened along their own direction (tip
speed, box) rather than distorted, so a clipped command still points where the controller wanted.
``SafetyEnvelope`` (numpy, one arm) is the node's last gate before ``servo_jp``;
``BatchedSafetyEnvelope`` (torch, N arms) applies the same rules inside every controller that
``modes.make_controller`` builds, so the batched evaluation measures the filtered commands the
robot receives. Both read ``config/safety.yaml``; tests hold them equal.
"""
import collections
import math

import numpy as np
import torch

from .. import paths
from ..config import Field, load_config, validate_section
from ..robot import psm_model

CONFIG_NAME = "safety.yaml"

SAFETY_SCHEMA = {
    "joint_margin_rad": Field(float, 0.02, "margin inside the revolute joint limits (rad)", low=0.0, high=0.5),
    "joint_margin_m": Field(float, 0.002, "margin inside the insertion limits (m)", low=0.0, high=0.05),
    # Defaults allow the method's own largest moves (a Phase I reorient turns the wrist by up to
    # ~70 deg in one cycle, the outer joints by < 9 deg, the insertion by < 11 mm) and nothing wild.
    "max_joint_step": Field(list, [0.17, 0.17, 0.012, 1.6, 1.6, 1.6],
                            "largest change per control cycle of each joint (rad, rad, m, rad, rad, rad)",
                            low=0.0, length=6),
    "max_tip_speed_m_s": Field(float, 0.15, "largest probe-tip speed (m/s)", low=0.0, high=1.0),
    "box_below_m": Field(float, 0.20, "box: how far the tip may go along the start probe axis (m)", low=0.0),
    "box_above_m": Field(float, 0.06, "box: how far the tip may go back against the start axis (m)", low=0.0),
    # The box must hold the task's workspace: the evaluation's 70 mm spread puts targets up to
    # 0.24 m across the start axis and 0.16 m along it (docs/safety.md). Shrink it to the phantom.
    "box_side_m": Field(float, 0.25, "box: how far the tip may go across the start axis (m)", low=0.0),
}


def load_safety_config(path=None):
    """The validated ``envelope`` section of ``config/safety.yaml`` (or of ``path``)."""
    path = paths.config_file(CONFIG_NAME) if path in (None, "") else path
    return load_config(path, {"envelope": SAFETY_SCHEMA})["envelope"]

#: What ``filter`` did: ``status`` in {'ok', 'clipped', 'refused'}; ``reason`` says why (or '').
Verdict = collections.namedtuple("Verdict", "status reason")


class SafetyEnvelope:
    """Joint limits with a margin, per-cycle step limits, tip speed and a Cartesian box."""

    def __init__(self, kinematics, section=None, control_period_s=0.1):
        self.cfg = validate_section(section, SAFETY_SCHEMA, "safety.yaml: envelope")
        if not control_period_s > 0:
            raise ValueError("control_period_s must be > 0, got %r" % (control_period_s,))
        self.kin = kinematics
        self.period = float(control_period_s)
        revolute = np.array([t == psm_model.REVOLUTE for t in psm_model.JOINT_TYPES])
        margin = np.where(revolute, self.cfg["joint_margin_rad"], self.cfg["joint_margin_m"])
        self.lower = psm_model.JOINT_LOWER + margin
        self.upper = psm_model.JOINT_UPPER - margin
        self.max_step = np.asarray(self.cfg["max_joint_step"], dtype=float)
        self.max_tip_step = self.cfg["max_tip_speed_m_s"] * self.period
        self.box = None  # (origin (3,), frame (3,3) columns = across, across, start axis)

    def set_box(self, start_tip, start_axis):
        """Centre the Cartesian box on the start pose (tip position and probe axis)."""
        tip = np.asarray(start_tip, dtype=float)
        axis = np.asarray(start_axis, dtype=float)
        if tip.shape != (3,) or axis.shape != (3,) or not (np.all(np.isfinite(tip)) and np.all(np.isfinite(axis))):
            raise ValueError("set_box needs a finite tip (3,) and axis (3,)")
        axis = axis / np.linalg.norm(axis)
        helper = np.array([1.0, 0.0, 0.0]) if abs(axis[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
        u = np.cross(axis, helper)
        u /= np.linalg.norm(u)
        v = np.cross(axis, u)
        self.box = (tip, np.stack([u, v, axis], axis=1))

    def in_box(self, tip, slack=1e-9):
        if self.box is None:
            return True
        origin, frame = self.box
        local = frame.T.dot(np.asarray(tip, dtype=float) - origin)
        side = self.cfg["box_side_m"] + slack
        return bool(abs(local[0]) <= side and abs(local[1]) <= side
                    and -self.cfg["box_above_m"] - slack <= local[2] <= self.cfg["box_below_m"] + slack)

    def _tip(self, q):
        return self.kin.probe_tip_axis(q)[0]

    def acceptable(self, q_current, q_out, slack=1e-9):
        """Whether ``q_out`` satisfies every rule relative to ``q_current`` (what tests check)."""
        q_out = np.asarray(q_out, dtype=float)
        if q_out.shape != (6,) or not np.all(np.isfinite(q_out)):
            return False
        if np.any(q_out < self.lower - slack) or np.any(q_out > self.upper + slack):
            return False
        if np.any(np.abs(q_out - q_current) > self.max_step + slack):
            return False
        tip_out = self._tip(q_out)
        if np.linalg.norm(tip_out - self._tip(q_current)) > self.max_tip_step + 1e-7:
            return False
        return self.in_box(tip_out, slack=1e-7)

    def step_fraction(self, q_from, setpoints):
        """The step's largest share of a cycle's allowance, as the node streams it: ``setpoints``
        (ticks, 6) from ``q_from`` (excluded) to the goal. Max over the joints of
        |dq| / max_joint_step, and over the ticks of ``ticks`` x the tip's move in that tick /
        (max_tip_speed x cycle). Streamed at that fraction of the nominal tick spacing or slower,
        no joint and no tick's tip chord moves faster than the envelope's speeds."""
        q_from = np.asarray(q_from, dtype=float).reshape(-1)
        path = np.vstack([q_from[None], np.asarray(setpoints, dtype=float).reshape(-1, 6)])
        ticks = len(path) - 1
        joints = float(np.max(np.abs(path[-1] - q_from) / self.max_step))
        tips = np.array([self._tip(q) for q in path])
        tick = float(np.max(np.linalg.norm(np.diff(tips, axis=0), axis=1)))
        return max(joints, tick * ticks / self.max_tip_step)

    def filter(self, q_current, q_command):
        """``(q_safe or None, Verdict)``: the setpoint to send, clipped, or None (send nothing)."""
        q_current = np.asarray(q_current, dtype=float).reshape(-1)
        q_command = np.asarray(q_command, dtype=float).reshape(-1)
        if q_current.shape != (6,) or not np.all(np.isfinite(q_current)):
            return None, Verdict("refused", "the arm's joint state is not 6 finite values")
        if q_command.shape != (6,) or not np.all(np.isfinite(q_command)):
            return None, Verdict("refused", "the command is not 6 finite joint values")
        # Inside the margin band (a clipped setpoint plus tracking error or noise) the command is
        # clipped back inside the margin, which moves the arm inward; only an arm beyond its
        # joint limits themselves is refused.
        if np.any(q_current < psm_model.JOINT_LOWER - 1e-9) or np.any(q_current > psm_model.JOINT_UPPER + 1e-9):
            return None, Verdict("refused", "the arm is beyond its joint limits: move it back inside (e.g. "
                                            "move_jp to the start pose) before servoing")
        tip_now = self._tip(q_current)
        if not self.in_box(tip_now):
            return None, Verdict("refused", "the probe tip is outside the safety box around the start pose")
        clipped = False
        q = np.clip(q_command, self.lower, self.upper)
        step = np.clip(q - q_current, -self.max_step, self.max_step)
        clipped |= not np.allclose(q_current + step, q_command, rtol=0.0, atol=1e-12)
        scale = 1.0
        for _ in range(40):  # shorten along the command's own direction until every rule holds
            q = q_current + scale * step
            tip = self._tip(q)
            fast = np.linalg.norm(tip - tip_now) > self.max_tip_step
            out = not self.in_box(tip)
            if not (fast or out):
                break
            scale *= 0.5
        else:
            # No step toward the command keeps the tip inside (at the box wall, pushing out): hold
            # where the arm is, which breaks no rule, unless it sits in the limit-margin band.
            if np.any(np.clip(q_current, self.lower, self.upper) != q_current):
                return None, Verdict("refused", "no step toward the command keeps the tip in the envelope")
            scale = 0.0
        clipped |= scale < 1.0
        q = np.clip(q, self.lower, self.upper)
        if not self.acceptable(q_current, q):
            return None, Verdict("refused", "the filtered command still breaks the envelope")
        if scale == 0.0:
            reason = "held: every step toward the command breaks the tip speed or the box"
        elif scale < 1.0:
            reason = "shortened to %.0f%% (tip speed or box)" % (100 * scale)
        elif clipped:
            reason = "clipped to the joint limits or the per-cycle step"
        else:
            reason = ""
        return q, Verdict("clipped" if clipped else "ok", reason)

    def check_setpoint(self, q_previous, q):
        """Why ``q`` may not be streamed after ``q_previous`` (a servo tick), or None if it may.

        The node's per-setpoint guard: each interpolated ``servo_jp`` setpoint must be finite,
        inside the limit margin and the box, and no further from the previous one than a whole
        cycle's step allows.
        """
        q = np.asarray(q, dtype=float).reshape(-1)
        if q.shape != (6,) or not np.all(np.isfinite(q)):
            return "the setpoint is not 6 finite joint values"
        if np.any(q < self.lower - 1e-9) or np.any(q > self.upper + 1e-9):
            return "the setpoint %s is outside the joint limits less their margin" % np.round(q, 4).tolist()
        if q_previous is not None:
            step = np.abs(q - np.asarray(q_previous, dtype=float).reshape(-1))
            if not np.all(step <= self.max_step + 1e-9):
                return "the setpoint jumps %s from the previous one (allowed %s per cycle)" % (
                    np.round(step, 4).tolist(), self.max_step.tolist())
        if not self.in_box(self._tip(q), slack=1e-7):
            return "the setpoint puts the probe tip outside the safety box around the start pose"
        return None


HARD_LOWER, HARD_UPPER = psm_model.JOINT_LOWER.tolist(), psm_model.JOINT_UPPER.tolist()

#: ``BatchedSafetyEnvelope.filter`` statuses, per arm.
STATUS_OK, STATUS_CLIPPED, STATUS_REFUSED = 0, 1, 2
STATUS_NAMES = {STATUS_OK: "ok", STATUS_CLIPPED: "clipped", STATUS_REFUSED: "refused"}


class BatchedSafetyEnvelope:
    """``SafetyEnvelope``'s rules for N arms at once, in torch (the controllers' side).

    ``filter(q_current, q_command, q_hold)`` returns ``(q_out, status)``: a refused arm gets
    ``q_hold`` (its last setpoint: the arm holds, as when the node sends nothing).
    """

    HALVINGS = 40

    def __init__(self, kinematics, n, section=None, control_period_s=0.1):
        self.cfg = validate_section(section, SAFETY_SCHEMA, "safety.yaml: envelope")
        if not control_period_s > 0:
            raise ValueError("control_period_s must be > 0, got %r" % (control_period_s,))
        self.kin, self.n = kinematics, int(n)
        dt, dev = kinematics.dtype, kinematics.device
        revolute = np.array([t == psm_model.REVOLUTE for t in psm_model.JOINT_TYPES])
        margin = np.where(revolute, self.cfg["joint_margin_rad"], self.cfg["joint_margin_m"])
        self.lower = torch.as_tensor(psm_model.JOINT_LOWER + margin, dtype=dt, device=dev)
        self.hard_lower = torch.as_tensor(psm_model.JOINT_LOWER, dtype=dt, device=dev)
        self.hard_upper = torch.as_tensor(psm_model.JOINT_UPPER, dtype=dt, device=dev)
        self.upper = torch.as_tensor(psm_model.JOINT_UPPER - margin, dtype=dt, device=dev)
        self.max_step = torch.as_tensor(self.cfg["max_joint_step"], dtype=dt, device=dev)
        self.max_tip_step = self.cfg["max_tip_speed_m_s"] * float(control_period_s)
        self.box_origin = torch.zeros(self.n, 3, dtype=dt, device=dev)
        self.box_frame = torch.eye(3, dtype=dt, device=dev).repeat(self.n, 1, 1)
        self.has_box = torch.zeros(self.n, dtype=torch.bool, device=dev)
        self.bad_box = torch.zeros(self.n, dtype=torch.bool, device=dev)  # start pose not finite
        self.counts = {"ok": 0, "clipped": 0, "refused": 0}

    def set_box(self, start_tip, start_axis, mask=None):
        """Centre each masked arm's box on its start tip (N, 3) and probe axis (N, 3)."""
        dt, dev = self.box_origin.dtype, self.box_origin.device
        tip = torch.as_tensor(start_tip, dtype=dt, device=dev).reshape(self.n, 3)
        axis = torch.as_tensor(start_axis, dtype=dt, device=dev).reshape(self.n, 3)
        mask = torch.ones(self.n, dtype=torch.bool, device=dev) if mask is None else \
            torch.as_tensor(mask, device=dev).reshape(self.n) != 0
        ok = torch.isfinite(tip).all(-1) & torch.isfinite(axis).all(-1) & (axis.norm(dim=-1) > 0)
        axis = axis / axis.norm(dim=-1, keepdim=True).clamp_min(1e-12)
        helper = torch.zeros_like(axis)
        use_x = axis[:, 0].abs() < 0.9
        helper[:, 0] = use_x.to(dt)
        helper[:, 1] = (~use_x).to(dt)
        u = torch.cross(axis, helper, dim=-1)
        u = u / u.norm(dim=-1, keepdim=True).clamp_min(1e-12)
        v = torch.cross(axis, u, dim=-1)
        frame = torch.stack([u, v, axis], dim=-1)
        self.box_origin = torch.where(mask.unsqueeze(-1), tip, self.box_origin)
        self.box_frame = torch.where(mask.view(-1, 1, 1), frame, self.box_frame)
        self.has_box = self.has_box | mask
        # An arm whose start pose is not finite gets no usable box: everything is refused.
        self.bad_box = torch.where(mask, ~ok, self.bad_box)

    def in_box(self, tip, slack=1e-9):
        local = torch.einsum("nji,nj->ni", self.box_frame, tip - self.box_origin)
        side = self.cfg["box_side_m"] + slack
        inside = (local[:, 0].abs() <= side) & (local[:, 1].abs() <= side) \
            & (local[:, 2] >= -self.cfg["box_above_m"] - slack) & (local[:, 2] <= self.cfg["box_below_m"] + slack)
        return (inside | ~self.has_box) & ~self.bad_box

    def _tip(self, q):
        return self.kin.probe_tip_axis(q)[0]

    def filter(self, q_current, q_command, q_hold=None):
        q_current = torch.as_tensor(q_current, dtype=self.lower.dtype, device=self.lower.device)
        q_command = torch.as_tensor(q_command, dtype=self.lower.dtype, device=self.lower.device)
        q_hold = q_current if q_hold is None else q_hold
        if self.n == 1:
            fast = self._filter_one(q_current, q_command, q_hold)
            if fast is not None:
                return fast
        finite = torch.isfinite(q_current).all(-1) & torch.isfinite(q_command).all(-1)
        cur = torch.where(finite.unsqueeze(-1), q_current, torch.zeros_like(q_current))
        cmd = torch.where(finite.unsqueeze(-1), q_command, cur)
        inside = ((cur >= self.hard_lower - 1e-9) & (cur <= self.hard_upper + 1e-9)).all(-1)  # see SafetyEnvelope
        tip_now = self._tip(cur)
        valid = finite & inside & self.in_box(tip_now)
        q = torch.minimum(torch.maximum(cmd, self.lower), self.upper)
        step = torch.minimum(torch.maximum(q - cur, -self.max_step), self.max_step)
        clipped = ((cur + step - cmd).abs() > 1e-12).any(-1)
        scale = torch.ones_like(cur[:, 0])
        settled = ~valid
        for _ in range(self.HALVINGS):
            q = cur + scale.unsqueeze(-1) * step
            tip = self._tip(q)
            bad = ((tip - tip_now).norm(dim=-1) > self.max_tip_step) | ~self.in_box(tip)
            bad = bad & ~settled
            if not bool(bad.any()):
                break
            scale = torch.where(bad, 0.5 * scale, scale)
        else:  # hold where the arm is (see SafetyEnvelope.filter), unless it is in the margin band
            band = (torch.minimum(torch.maximum(cur, self.lower), self.upper) != cur).any(-1)
            valid = valid & ~(bad & band)
            scale = torch.where(bad, torch.zeros_like(scale), scale)
        clipped = clipped | (scale < 1.0)
        q = torch.minimum(torch.maximum(cur + scale.unsqueeze(-1) * step, self.lower), self.upper)
        status = torch.where(clipped, torch.full_like(scale, STATUS_CLIPPED, dtype=torch.long),
                             torch.full_like(scale, STATUS_OK, dtype=torch.long))
        status = torch.where(valid, status, torch.full_like(status, STATUS_REFUSED))
        q = torch.where(valid.unsqueeze(-1), q, q_hold)
        for code, name in STATUS_NAMES.items():
            self.counts[name] += int((status == code).sum())
        return q, status

    # -- one arm (the robot node's batch of one) ------------------------------------------------

    def _filter_one(self, q_current, q_command, q_hold):
        """``filter`` for one float64 arm on the CPU, or None where the general path must run.

        The same rules in the same order. The joint arithmetic (clamps, the step, its halvings)
        is done on Python floats: IEEE doubles with the same exactly rounded operations as the
        batched path's tensors, so the setpoint is that path's, bit for bit. The probe tips come
        from the same torch forward kinematics (the current and the commanded pose in one call);
        the speed and box tests read them as floats. A handful of torch calls instead of ~80:
        most of an envelope cycle at N = 1 was per-call overhead. test_fast_paths holds the two
        paths equal.
        """
        lower = self.lower
        if lower.dtype != torch.float64 or lower.device.type != "cpu" or tuple(q_current.shape) != (1, 6) \
                or tuple(q_command.shape) != (1, 6) or not torch.is_tensor(q_hold) \
                or tuple(q_hold.shape) != (1, 6) or q_hold.dtype != torch.float64:
            return None
        low, high, max_step, has_box, bad_box, box = self._one_state()
        cur = q_current.tolist()[0]
        cmd = q_command.tolist()[0]
        isfinite = math.isfinite
        if not (all(isfinite(v) for v in cur) and all(isfinite(v) for v in cmd)) or bad_box \
                or not all(lo - 1e-9 <= c <= hi + 1e-9 for c, lo, hi in zip(cur, HARD_LOWER, HARD_UPPER)):
            return self._refused_one(q_hold)
        # q = clamp(cmd, limits); step = clamp(q - cur, +-max_step) (finite values: min/max agree
        # with torch.minimum/maximum)
        step = [min(max(min(max(c, lo), hi) - u, -m), m) for c, u, lo, hi, m in zip(cmd, cur, low, high, max_step)]
        clipped = any(abs(u + d - c) > 1e-12 for u, d, c in zip(cur, step, cmd))
        first = [u + d for u, d in zip(cur, step)]
        tips = self.kin.probe_tip_axis(torch.tensor([cur, first], dtype=torch.float64))[0].tolist()
        tip_now = tips[0]
        if has_box:
            (ox, oy, oz), ((f00, f01, f02), (f10, f11, f12), (f20, f21, f22)) = box
            c = self.cfg
            side, above, below = c["box_side_m"] + 1e-9, -c["box_above_m"] - 1e-9, c["box_below_m"] + 1e-9

            def in_box(tip):  # local = frame^T (tip - origin), the batched path's einsum
                dx, dy, dz = tip[0] - ox, tip[1] - oy, tip[2] - oz
                return abs(f00 * dx + f10 * dy + f20 * dz) <= side and abs(f01 * dx + f11 * dy + f21 * dz) <= side \
                    and above <= f02 * dx + f12 * dy + f22 * dz <= below
        else:
            def in_box(tip):
                return True
        if not in_box(tip_now):
            return self._refused_one(q_hold)
        scale = 1.0
        tip = tips[1]
        tx, ty, tz = tip_now
        for i in range(self.HALVINGS):
            if i:
                q = [u + scale * d for u, d in zip(cur, step)]
                tip = self.kin.probe_tip_axis(torch.tensor([q], dtype=torch.float64))[0][0].tolist()
            dx, dy, dz = tip[0] - tx, tip[1] - ty, tip[2] - tz
            if not (math.sqrt(dx * dx + dy * dy + dz * dz) > self.max_tip_step or not in_box(tip)):
                break
            scale = 0.5 * scale
        else:  # hold where the arm is, unless it is in the margin band (as the batched path)
            if any(min(max(u, lo), hi) != u for u, lo, hi in zip(cur, low, high)):
                return self._refused_one(q_hold)
            scale = 0.0
        clipped = clipped or scale < 1.0
        q = [min(max(u + scale * d, lo), hi) for u, d, lo, hi in zip(cur, step, low, high)]
        code = STATUS_CLIPPED if clipped else STATUS_OK
        self.counts[STATUS_NAMES[code]] += 1
        return torch.tensor([q], dtype=torch.float64), torch.tensor([code], dtype=torch.long)

    def _one_state(self):
        """The limits and arm 0's box as Python floats, read again only when a box tensor was
        replaced or changed in place (set_box; tensor versions count in-place writes)."""
        tensors = (self.lower, self.upper, self.max_step, self.has_box, self.bad_box, self.box_origin, self.box_frame)
        key = tuple((id(t), t._version) for t in tensors)
        cache = getattr(self, "_one_cache", None)
        if cache is None or cache[0] != key:
            state = (self.lower.tolist(), self.upper.tolist(), self.max_step.tolist(), bool(self.has_box[0]),
                     bool(self.bad_box[0]), (self.box_origin[0].tolist(), self.box_frame[0].tolist()))
            cache = self._one_cache = (key, state, tensors)  # (holding the tensors keeps their ids unique)
        return cache[1]

    def _refused_one(self, q_hold):
        self.counts["refused"] += 1
        return q_hold.clone(), torch.tensor([STATUS_REFUSED], dtype=torch.long)
