"""The safety envelope: the one filter every joint command passes through before it reaches the arm.

Given the arm's current joints and a commanded setpoint, ``SafetyEnvelope.filter`` returns a
setpoint that is guaranteed to be

- finite, and within the joint limits shrunk by a margin;
- at most ``max_joint_step`` away from the current joints, per joint, per control cycle;
- such that the probe tip moves at most ``max_tip_speed`` times the cycle time;
- with the probe tip inside a box around the start pose (once a box is set),

or it refuses: it returns ``None`` with the reason, and the caller sends nothing (the arm holds).
Commands are clipped (joint limits, step size) or shortened along their own direction (tip
speed, box) rather than distorted, so a clipped command still points where the controller wanted.
Pure Python on numpy: the node, the mock-driven tests and the batched evaluation share it.
"""
import collections

import numpy as np

from . import psm_model
from .config import Field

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
    "box_side_m": Field(float, 0.15, "box: how far the tip may go across the start axis (m)", low=0.0),
}

#: What ``filter`` did: ``status`` in {'ok', 'clipped', 'refused'}; ``reason`` says why (or '').
Verdict = collections.namedtuple("Verdict", "status reason")


class SafetyEnvelope(object):
    """Joint limits with a margin, per-cycle step limits, tip speed and a Cartesian box."""

    def __init__(self, kinematics, section=None, control_period_s=0.1):
        from .config import validate_section

        self.cfg = validate_section(section, SAFETY_SCHEMA, "safety")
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

    def filter(self, q_current, q_command):
        """``(q_safe or None, Verdict)``: the setpoint to send, clipped, or None (send nothing)."""
        q_current = np.asarray(q_current, dtype=float).reshape(-1)
        q_command = np.asarray(q_command, dtype=float).reshape(-1)
        if q_current.shape != (6,) or not np.all(np.isfinite(q_current)):
            return None, Verdict("refused", "the arm's joint state is not 6 finite values")
        if q_command.shape != (6,) or not np.all(np.isfinite(q_command)):
            return None, Verdict("refused", "the command is not 6 finite joint values")
        if np.any(q_current < self.lower - 1e-9) or np.any(q_current > self.upper + 1e-9):
            return None, Verdict("refused", "the arm is within the joint-limit margin already: move it back "
                                            "inside (e.g. move_jp to the start pose) before servoing")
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
            return None, Verdict("refused", "no step toward the command keeps the tip in the envelope")
        clipped |= scale < 1.0
        q = np.clip(q, self.lower, self.upper)
        if not self.acceptable(q_current, q):
            return None, Verdict("refused", "the filtered command still breaks the envelope")
        if scale < 1.0:
            reason = "shortened to %.0f%% (tip speed or box)" % (100 * scale)
        elif clipped:
            reason = "clipped to the joint limits or the per-cycle step"
        else:
            reason = ""
        return q, Verdict("clipped" if clipped else "ok", reason)
