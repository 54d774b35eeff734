"""URDF <-> KDL: our own URDF-to-PyKDL chain converter, and the PSM URDF written from the DH table.

``chain_from_urdf`` does what ``kdl_parser_py`` would (that package is not available here): it
walks the URDF tree from the tip link up to the base link and turns each joint into a KDL segment
whose joint axis is expressed in the parent link frame and whose tip is the child link frame.

``psm_urdf_xml`` writes the PSM chain of ``dh_kinematics.split_chain`` as a mesh-less URDF
(``scripts/generate_psm_urdf.py`` writes the shipped file with it).
"""
import math
import os

import numpy as np

from . import dh_kinematics, psm_model

try:  # PyKDL is only needed for the converter, not for writing the URDF text
    import PyKDL
except ImportError:  # pragma: no cover - the package depends on python3-pykdl
    PyKDL = None


class UrdfChainError(ValueError):
    """The URDF cannot give the requested chain (missing or unconnected links, bad joints)."""


# ---------------------------------------------------------------------------------------------
# rotation helpers (URDF rpy = fixed-axis roll about x, then pitch about y, then yaw about z)

def rpy_to_matrix(rpy):
    r, p, y = rpy
    cr, sr, cp, sp, cy, sy = math.cos(r), math.sin(r), math.cos(p), math.sin(p), math.cos(y), math.sin(y)
    return np.array([
        [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
        [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
        [-sp, cp * sr, cp * cr],
    ])


def matrix_to_rpy(rot):
    """Roll, pitch, yaw of a rotation matrix; at pitch = +-pi/2 the yaw is taken as 0."""
    rot = np.asarray(rot, dtype=float)
    cos_pitch = math.hypot(rot[0, 0], rot[1, 0])
    pitch = math.atan2(-rot[2, 0], cos_pitch)
    if cos_pitch < 1e-9:  # gimbal lock: only roll -/+ yaw is defined
        return math.atan2(-rot[1, 2], rot[1, 1]), pitch, 0.0
    return math.atan2(rot[2, 1], rot[2, 2]), pitch, math.atan2(rot[1, 0], rot[0, 0])


def pose_matrix(xyz, rpy):
    """4x4 pose of a URDF ``origin`` (translation ``xyz`` then rotation ``rpy``)."""
    out = np.eye(4)
    out[:3, :3] = rpy_to_matrix(rpy)
    out[:3, 3] = xyz
    return out


# ---------------------------------------------------------------------------------------------
# URDF -> KDL

def _load_robot(urdf_xml_or_path):
    from urdf_parser_py.urdf import URDF

    text = urdf_xml_or_path
    if not isinstance(text, str):
        raise UrdfChainError("expected URDF XML or a file path, got %r" % (type(text).__name__,))
    if not text.lstrip().startswith("<"):
        if not os.path.isfile(text):
            raise UrdfChainError("URDF file %s does not exist" % text)
        with open(text) as stream:
            text = stream.read()
    try:
        return URDF.from_xml_string(text)
    except Exception as exc:  # urdf_parser_py raises assorted types for malformed input
        raise UrdfChainError("cannot parse the URDF: %s" % exc)


def _kdl_frame(origin):
    xyz = origin.xyz if origin is not None and origin.xyz is not None else (0.0, 0.0, 0.0)
    rpy = origin.rpy if origin is not None and origin.rpy is not None else (0.0, 0.0, 0.0)
    return PyKDL.Frame(PyKDL.Rotation.RPY(*rpy), PyKDL.Vector(*xyz))


def _kdl_segment(joint):
    """A KDL segment for one URDF joint; returns (segment, (lower, upper) or None if fixed)."""
    frame = _kdl_frame(joint.origin)
    kind = joint.type
    if kind == "fixed":
        return PyKDL.Segment(joint.child, PyKDL.Joint(joint.name, PyKDL.Joint.Fixed), frame), None
    if kind not in ("revolute", "continuous", "prismatic"):
        raise UrdfChainError("joint %r has type %r; only revolute, continuous, prismatic and fixed "
                             "joints are supported" % (joint.name, kind))
    axis = np.asarray(joint.axis if joint.axis is not None else (1.0, 0.0, 0.0), dtype=float)
    norm = np.linalg.norm(axis)
    if not np.isfinite(norm) or norm < 1e-12:
        raise UrdfChainError("joint %r has a zero or invalid axis %s" % (joint.name, axis.tolist()))
    axis_in_parent = frame.M * PyKDL.Vector(*(axis / norm))
    jtype = PyKDL.Joint.TransAxis if kind == "prismatic" else PyKDL.Joint.RotAxis
    kdl_joint = PyKDL.Joint(joint.name, frame.p, axis_in_parent, jtype)
    if kind == "continuous":
        limits = (-math.inf, math.inf)
    else:
        if joint.limit is None or joint.limit.lower is None or joint.limit.upper is None:
            raise UrdfChainError("%s joint %r has no <limit lower upper>" % (kind, joint.name))
        limits = (float(joint.limit.lower), float(joint.limit.upper))
        if not limits[0] <= limits[1]:
            raise UrdfChainError("joint %r has lower limit %g above upper limit %g"
                                 % (joint.name, limits[0], limits[1]))
    return PyKDL.Segment(joint.child, kdl_joint, frame), limits


def chain_from_urdf(urdf_xml_or_path, base_link, tip_link):
    """KDL chain from ``base_link`` to ``tip_link`` of a URDF (XML text or a file path).

    Returns ``(chain, joint_names, lower, upper)`` for the movable joints in chain order
    (continuous joints get infinite limits). Raises ``UrdfChainError`` (a ValueError) when a
    link is missing, the tip does not hang below the base, or a joint is unsupported.
    """
    if PyKDL is None:  # pragma: no cover
        raise ImportError("PyKDL is not installed (Debian: python3-pykdl)")
    robot = _load_robot(urdf_xml_or_path)
    links = set(robot.link_map)
    for role, name in (("base", base_link), ("tip", tip_link)):
        if name not in links:
            raise UrdfChainError("%s link %r is not in the URDF (links: %s)"
                                 % (role, name, ", ".join(sorted(links))))
    parent_joint = {joint.child: joint for joint in robot.joints}
    joints = []
    link = tip_link
    while link != base_link:
        if link not in parent_joint:
            raise UrdfChainError("tip link %r is not below base link %r in the URDF tree"
                                 % (tip_link, base_link))
        joint = parent_joint[link]
        joints.append(joint)
        link = joint.parent
    chain = PyKDL.Chain()
    names, lower, upper = [], [], []
    for joint in reversed(joints):
        segment, limits = _kdl_segment(joint)
        chain.addSegment(segment)
        if limits is not None:
            names.append(joint.name)
            lower.append(limits[0])
            upper.append(limits[1])
    return chain, names, np.array(lower), np.array(upper)


# ---------------------------------------------------------------------------------------------
# DH -> URDF text

def _num(value):
    """Shortest exact text of a float; values within 1e-15 of zero are written as 0."""
    value = float(value)
    if abs(value) < 1e-15:
        value = 0.0
    return repr(value)


def _origin_xml(pose):
    rpy = matrix_to_rpy(pose[:3, :3])
    check = pose_matrix(pose[:3, 3], rpy)
    if np.abs(check - pose).max() > 1e-12:  # pragma: no cover - guards the rpy conversion
        raise AssertionError("rpy conversion lost precision: %s" % np.abs(check - pose).max())
    return '<origin xyz="%s" rpy="%s"/>' % (" ".join(_num(v) for v in pose[:3, 3]),
                                              " ".join(_num(v) for v in rpy))


def psm_urdf_xml(instrument=psm_model.DEFAULT_INSTRUMENT, probe_xyz=(0.0, 0.0, 0.0),
                 probe_rpy=(0.0, 0.0, 0.0), robot_name="psm_prograsp_probe"):
    """Mesh-less URDF of the PSM: ``PSM_base`` (DH frame 0, at the RCM) ... ``jaw_tip`` and a
    fixed ``gamma_probe_tip`` at ``probe_xyz``/``probe_rpy`` in the jaw-tip frame."""
    frames = dh_kinematics.split_chain(instrument)
    link_names = ["PSM_base"] + ["%s_link" % name for name in psm_model.JOINT_NAMES]
    lines = [
        '<?xml version="1.0"?>',
        "<!-- Generated by scripts/generate_psm_urdf.py from dvrk_radioguide.robot.psm_model.dh_table(%r);"
        % instrument,
        "     do not edit by hand. Kinematics only: no meshes, no inertias. Each joint origin holds",
        "     the constant part of the modified-DH chain (see dh_kinematics.split_chain); effort is",
        "     not modelled (0), velocity is the move_jp limit. -->",
        '<robot name="%s">' % robot_name,
        '  <link name="PSM_base"/>',
    ]
    for i, name in enumerate(psm_model.JOINT_NAMES):
        kind = "revolute" if psm_model.JOINT_TYPES[i] == psm_model.REVOLUTE else "prismatic"
        lines += [
            '  <link name="%s"/>' % link_names[i + 1],
            '  <joint name="%s" type="%s">' % (name, kind),
            '    <parent link="%s"/>' % link_names[i],
            '    <child link="%s"/>' % link_names[i + 1],
            "    " + _origin_xml(frames[i]),
            '    <axis xyz="0 0 1"/>',
            '    <limit lower="%s" upper="%s" effort="0" velocity="%s"/>'
            % (_num(psm_model.JOINT_LOWER[i]), _num(psm_model.JOINT_UPPER[i]),
               _num(psm_model.MOVE_JP_MAX_VEL[i])),
            "  </joint>",
        ]
    probe = pose_matrix(probe_xyz, probe_rpy)
    for parent, child, pose in ((link_names[-1], "jaw_tip", frames[-1]),
                                ("jaw_tip", "gamma_probe_tip", probe)):
        lines += [
            '  <link name="%s"/>' % child,
            '  <joint name="%s_joint" type="fixed">' % child,
            '    <parent link="%s"/>' % parent,
            '    <child link="%s"/>' % child,
            "    " + _origin_xml(pose),
            "  </joint>",
        ]
    lines.append("</robot>")
    return "\n".join(lines) + "\n"
