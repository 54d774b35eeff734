"""Modified-DH forward kinematics of the PSM in numpy: the reference the other models are tested on.

``fk_dh`` composes the DH rows of ``psm_model.dh_table`` literally (Craig's convention,
``RotX(alpha) TransX(a) RotZ(theta) TransZ(d)``) and then ``psm_model.TOOL_TIP_OFFSET``. It knows
nothing of the URDF or of KDL, so agreement with them is evidence, not a tautology.

``split_chain`` rewrites the same chain as constant frames between pure joint motions, the form a
URDF (and the batched torch model) needs; it is checked against ``fk_dh`` by the tests.
"""
import math

import numpy as np

from . import psm_model


def rot_x(angle):
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[1.0, 0.0, 0.0, 0.0], [0.0, c, -s, 0.0], [0.0, s, c, 0.0], [0.0, 0.0, 0.0, 1.0]])


def rot_z(angle):
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, -s, 0.0, 0.0], [s, c, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]])


def trans(x=0.0, y=0.0, z=0.0):
    out = np.eye(4)
    out[:3, 3] = (x, y, z)
    return out


def dh_transform(alpha, a, theta, d):
    """One modified-DH link: ``RotX(alpha) TransX(a) RotZ(theta) TransZ(d)``."""
    return rot_x(alpha).dot(trans(x=a)).dot(rot_z(theta)).dot(trans(z=d))


def check_q(q):
    """``q`` as a float array of shape (6,); ValueError for a wrong length or non-finite values."""
    q = np.asarray(q, dtype=float)
    if q.shape != (psm_model.N_JOINTS,):
        raise ValueError("joint vector must have %d values, got shape %s" % (psm_model.N_JOINTS, q.shape))
    if not np.all(np.isfinite(q)):
        raise ValueError("joint vector must be finite, got %s" % (q.tolist(),))
    return q


def fk_dh(q, instrument=psm_model.DEFAULT_INSTRUMENT):
    """Jaw-tip pose (4, 4) in DH frame 0 (at the RCM) for one joint vector."""
    q = check_q(q)
    pose = np.eye(4)
    for qi, (kind, alpha, a, d, offset) in zip(q, psm_model.dh_table(instrument)):
        if kind == psm_model.REVOLUTE:
            pose = pose.dot(dh_transform(alpha, a, qi + offset, d))
        else:
            pose = pose.dot(dh_transform(alpha, a, 0.0, qi + offset))
    return pose.dot(psm_model.TOOL_TIP_OFFSET)


def fk_dh_batch(q, instrument=psm_model.DEFAULT_INSTRUMENT):
    """Jaw-tip poses (N, 4, 4) for joint vectors ``q`` of shape (N, 6)."""
    q = np.asarray(q, dtype=float)
    if q.ndim != 2 or q.shape[1] != psm_model.N_JOINTS:
        raise ValueError("joint array must have shape (N, %d), got %s" % (psm_model.N_JOINTS, q.shape))
    if len(q) == 0:
        return np.zeros((0, 4, 4))
    return np.stack([fk_dh(row, instrument) for row in q])


def split_chain(instrument=psm_model.DEFAULT_INSTRUMENT):
    """The DH chain as ``F0 J1(q1) F1 J2(q2) ... J6(q6) F6``; returns ``[F0, ..., F6]``.

    ``J_i`` is ``RotZ(q_i)`` (revolute) or ``TransZ(q_i)`` (prismatic). The split is exact: in
    ``RotX(alpha) TransX(a) RotZ(q + offset) TransZ(d)`` the rotation ``RotZ(offset)`` and the
    shift ``TransZ(d)`` commute with ``RotZ(q)``, so they move to the right, into the next
    constant frame; likewise ``TransZ(offset)`` for the prismatic joint. ``F6`` ends at the
    jaw tip (``TOOL_TIP_OFFSET`` included).
    """
    rows = psm_model.dh_table(instrument)
    frames = []
    after = np.eye(4)  # what is left of the previous link once its joint motion is taken out
    for kind, alpha, a, d, offset in rows:
        frames.append(after.dot(rot_x(alpha)).dot(trans(x=a)))
        if kind == psm_model.REVOLUTE:
            after = rot_z(offset).dot(trans(z=d))
        else:
            after = trans(z=offset)
    frames.append(after.dot(psm_model.TOOL_TIP_OFFSET))
    return frames
