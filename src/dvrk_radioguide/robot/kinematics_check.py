"""Do our kinematics agree with the arm's? A start-up check before anything moves.

The dVRK console computes the jaw-tip pose from its own kinematics file for the instrument it
believes is mounted and publishes it on ``local/measured_cp`` (the chain from the RCM) and
``measured_cp`` (the same, after the arm's base frame). Our forward kinematics of the same
``measured_js`` must give the same pose: if it does not, every probe position the node computes
is off (a Large Needle Driver's shaft is 51 mm shorter than a ProGrasp S's), and a run would
declare a source found where it is not.

``compare_with_console`` takes pairs of (joints, console pose) and returns the largest position
and rotation differences, and, when they exceed the tolerance, what the difference looks like:
another known instrument that matches the console, or a constant transform between the two (a
base frame, or a console kinematics file of its own).
"""
import collections

import numpy as np

from . import dh_kinematics, psm_model

#: Position and rotation tolerances of the check. The console rounds its poses to 1e-6 m and its
#: pi/2 to 1.5708 (2e-6 m at the tip); samples taken a few ms apart while the arm stands still
#: differ by far less than these. The smallest instrument difference (0.0016 m of wrist-yaw a
#: between the ProGrasp and the Large Needle Driver of one generation) is well above them.
POSITION_TOLERANCE_M = 0.5e-3
ROTATION_TOLERANCE_RAD = np.radians(0.5)

KinematicsVerdict = collections.namedtuple(
    "KinematicsVerdict", "ok position_error_m rotation_error_rad samples diagnosis best_instrument")


class KinematicsCheckError(ValueError):
    """The check has nothing to compare (no samples, bad poses)."""


def _rotation_angle(r_a, r_b):
    cos = (np.trace(r_a.T.dot(r_b)) - 1.0) / 2.0
    return float(np.arccos(np.clip(cos, -1.0, 1.0)))


def _errors(poses_ours, poses_console):
    pos = max(float(np.linalg.norm(a[:3, 3] - b[:3, 3])) for a, b in zip(poses_ours, poses_console))
    rot = max(_rotation_angle(a[:3, :3], b[:3, :3]) for a, b in zip(poses_ours, poses_console))
    return pos, rot


def compare_with_console(samples, fk_jaw, instrument, position_tol=POSITION_TOLERANCE_M,
                         rotation_tol=ROTATION_TOLERANCE_RAD):
    """Compare our jaw-tip FK (``fk_jaw(q) -> (4, 4)``) with the console's poses.

    ``samples``: (q (6,), pose (4, 4)) pairs, the console's jaw-tip pose for those joints.
    ``instrument``: the one our kinematics were built for (named in the diagnosis). Returns a
    ``KinematicsVerdict``; ``diagnosis`` is None when ``ok``, else one sentence that says what
    differs and how to fix it.
    """
    qs, console = [], []
    for q, pose in samples:
        q = np.asarray(q, dtype=float).reshape(-1)
        pose = np.asarray(pose, dtype=float)
        if q.shape != (6,) or pose.shape != (4, 4) or not (np.all(np.isfinite(q)) and np.all(np.isfinite(pose))):
            raise KinematicsCheckError("a kinematics check sample needs 6 finite joints and a finite 4x4 pose")
        qs.append(q)
        console.append(pose)
    if not qs:
        raise KinematicsCheckError("no (measured_js, measured_cp) pairs to compare")
    ours = [np.asarray(fk_jaw(q), dtype=float) for q in qs]
    pos, rot = _errors(ours, console)
    if pos <= position_tol and rot <= rotation_tol:
        return KinematicsVerdict(True, pos, rot, len(qs), None, instrument)
    what = ("our forward kinematics (instrument %s) and the console's measured_cp differ by %.1f mm and "
            "%.2f deg over %d samples (tolerance %.1f mm, %.2f deg)"
            % (instrument, 1e3 * pos, np.degrees(rot), len(qs), 1e3 * position_tol, np.degrees(rotation_tol)))
    # Another instrument that explains the console?
    best, best_err = None, None
    for name in sorted(psm_model.INSTRUMENTS):
        if name == instrument:
            continue
        other_pos, other_rot = _errors([dh_kinematics.fk_dh(q, name) for q in qs], console)
        if other_pos <= position_tol and other_rot <= rotation_tol and (best_err is None or other_pos < best_err):
            best, best_err = name, other_pos
    if best is not None:
        return KinematicsVerdict(False, pos, rot, len(qs), "%s; the console's poses match %s (within %.2f mm): "
                                 "the console has that instrument. Fix: _instrument:=%s, or mount %s and set "
                                 "the console's tool type" % (what, best, 1e3 * best_err, best, instrument), best)
    # A constant transform between the two (the console's base frame, or its own kinematics file)?
    offsets = [c.dot(np.linalg.inv(o)) for o, c in zip(ours, console)]
    spread_pos, spread_rot = _errors(offsets, [offsets[0]] * len(offsets))
    if len(qs) > 1 and spread_pos <= position_tol and spread_rot <= rotation_tol:
        t = offsets[0]
        return KinematicsVerdict(False, pos, rot, len(qs), "%s, by one constant transform (%.1f mm, %.2f deg): the "
                                 "console's poses are in another frame (a base frame: compare with "
                                 "local/measured_cp) or from another kinematics file. Fix: check the console's "
                                 "base frame and kinematics file against _instrument" % (
                                     what, 1e3 * np.linalg.norm(t[:3, 3]),
                                     np.degrees(_rotation_angle(np.eye(3), t[:3, :3]))), None)
    return KinematicsVerdict(False, pos, rot, len(qs), "%s, and no known instrument (%s) explains it. Fix: check "
                             "the console's kinematics file and tool type, and the probe transform of "
                             "config/kinematics.yaml" % (what, ", ".join(sorted(psm_model.INSTRUMENTS))), None)
