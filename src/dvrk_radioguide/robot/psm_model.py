"""Facts about the dVRK Patient Side Manipulator, in one place.

Everything here comes from the dVRK 2.2 sources as gathered in the project's dVRK interface notes
(modified DH in Craig's convention, joint limits, home pose, trajectory limits and the PID
tracking tolerances that send the real arm to FAULT). Other modules import these constants;
none of them writes its own copy.
"""
import math

import numpy as np

#: Joint names as dVRK 2.2 publishes them on ``measured_js``.
JOINT_NAMES = (
    "outer_yaw",
    "outer_pitch",
    "outer_insertion",
    "outer_roll",
    "outer_wrist_pitch",
    "outer_wrist_yaw",
)
#: The short names dVRK 2.3 uses for the same joints, accepted as an alias on input.
JOINT_NAMES_23 = ("yaw", "pitch", "insertion", "roll", "wrist_pitch", "wrist_yaw")
JAW_JOINT_NAME = "jaw"

N_JOINTS = 6
REVOLUTE, PRISMATIC = "R", "P"
JOINT_TYPES = (REVOLUTE, REVOLUTE, PRISMATIC, REVOLUTE, REVOLUTE, REVOLUTE)

#: Joint limits (rad, rad, m, rad, rad, rad).
JOINT_LOWER = np.array([-1.588, -0.925025, 0.0, -4.53786, -1.39626, -1.39626])
JOINT_UPPER = np.array([1.588, 0.925025, 0.24, 4.53786, 1.39626, 1.39626])
JAW_LOWER, JAW_UPPER = -0.349066, 1.39626

#: Where ``home`` takes the arm.
HOME_JP = np.array([0.0, 0.0, 0.12, 0.0, 0.0, 0.0])

#: The instruments a drop-in probe can be held in, by the dVRK's tool name (``NAME:model``, as
#: the console's ``set_tool_type`` takes it), and their instrument-dependent DH values:
#: (roll d in m, wrist-yaw a in m). From the dVRK's own tool definitions,
#: sawIntuitiveResearchKit ``share/tool/<NAME>_<model>.json`` (dVRK 2.2 and 2.3; the geared
#: revisions of 420093 and 420006 share the DH of the others and differ only in coupling). The
#: S/Si instruments (42xxxx) have the longer shaft (0.4670 m), the Classic ones (40xxxx) 0.4162 m.
INSTRUMENTS = {
    "PROGRASP_FORCEPS:420093": (0.4670, 0.0107),
    "PROGRASP_FORCEPS:400093": (0.4162, 0.0107),
    "LARGE_NEEDLE_DRIVER:420006": (0.4670, 0.0091),
    "LARGE_NEEDLE_DRIVER:400006": (0.4162, 0.0091),
}
#: The paper's instrument.
DEFAULT_INSTRUMENT = "PROGRASP_FORCEPS:420093"

#: Applied after the DH chain to get the jaw-tip frame.
TOOL_TIP_OFFSET = np.array(
    [[0.0, -1.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0], [-1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0]]
)

#: ``move_jp`` trajectory limits of the real arm (per joint: velocity, acceleration).
#: The dVRK gives 1080 deg/s for the wrist and no separate wrist acceleration; we use
#: 1080 deg/s^2 for it (documented choice).
MOVE_JP_MAX_VEL = np.array(
    [math.radians(90), math.radians(90), 0.2, math.radians(1080), math.radians(1080), math.radians(1080)]
)
MOVE_JP_MAX_ACC = np.array(
    [math.radians(90), math.radians(90), 0.2, math.radians(1080), math.radians(1080), math.radians(1080)]
)
MOVE_JP_GOAL_TOLERANCE = math.radians(3.0)

#: PID tracking tolerance: a setpoint farther than this from the measured position faults the arm.
SERVO_TRACKING_TOLERANCE = np.array(
    [math.radians(20), math.radians(20), 0.020, math.radians(35), math.radians(35), math.radians(35)]
)

#: Rate of the dVRK's periodic topics and of its ROS bridge.
PUBLISH_RATE_HZ = 100.0


def check_instrument(name):
    """The instrument's name as ``INSTRUMENTS`` knows it, or ``ValueError`` naming the known ones."""
    text = str(name).strip()
    if text not in INSTRUMENTS:
        raise ValueError("unknown instrument %r; known: %s (the dVRK's tool names, as the console's "
                         "set_tool_type takes them)" % (name, ", ".join(sorted(INSTRUMENTS))))
    return text


def dh_table(instrument=DEFAULT_INSTRUMENT):
    """Modified-DH rows ``(type, alpha, a, d, offset)`` for the six PSM joints.

    Craig's convention: ``T_i = RotX(alpha) TransX(a) RotZ(theta) TransZ(d)``; for a revolute
    joint ``theta = q + offset`` and ``d`` is fixed, for the prismatic joint ``d = q + offset``.
    """
    roll_d, wrist_a = INSTRUMENTS[check_instrument(instrument)]
    half_pi = math.pi / 2.0
    return (
        (REVOLUTE, half_pi, 0.0, 0.0, half_pi),
        (REVOLUTE, -half_pi, 0.0, 0.0, -half_pi),
        (PRISMATIC, half_pi, 0.0, 0.0, -0.4318),
        (REVOLUTE, 0.0, 0.0, roll_d, 0.0),
        (REVOLUTE, -half_pi, 0.0, 0.0, -half_pi),
        (REVOLUTE, -half_pi, wrist_a, 0.0, -half_pi),
    )


def joint_order(names):
    """Indices that reorder a message's joints into the dVRK order.

    ``names`` may use the 2.2 or the 2.3 names (not mixed). Raises ``ValueError`` naming what
    is wrong when a joint is missing, unknown or repeated.
    """
    names = list(names)
    for known in (JOINT_NAMES, JOINT_NAMES_23):
        if set(names) <= set(known) and len(set(names)) == len(names):
            missing = [n for n in known if n not in names]
            if missing:
                raise ValueError("joint state lacks joints %s (got %s)" % (missing, names))
            return [names.index(n) for n in known]
    unknown = [n for n in names if n not in JOINT_NAMES and n not in JOINT_NAMES_23]
    if unknown:
        raise ValueError("unknown joint names %s; expected %s" % (unknown, list(JOINT_NAMES)))
    raise ValueError("joint names %s repeat a joint or mix the 2.2 and 2.3 names" % names)


def within_limits(q, margin=0.0):
    """True where every joint of ``q`` (shape (..., 6)) lies within the limits shrunk by margin."""
    q = np.asarray(q, dtype=float)
    return np.all((q >= JOINT_LOWER + margin) & (q <= JOINT_UPPER - margin), axis=-1)
