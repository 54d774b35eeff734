"""KDL kinematics of the PSM holding the gamma probe: FK of the jaw tip and probe tip, IK in limits.

The chain ``PSM_base`` (DH frame 0, at the RCM) -> ``jaw_tip`` comes from the shipped URDF
through our own converter; the probe is a fixed transform after the jaw tip (``probe_xyz`` /
``probe_rpy``, from ``config/kinematics.yaml``). IK results are always checked by FK: a pose
that cannot be reached within the joint limits raises ``IKError``, never a wrong answer.
"""
import math

import numpy as np
import PyKDL

from .. import config, paths
from . import psm_model, urdf_kdl
from .dh_kinematics import check_q

URDF_FILE = ("urdf", "psm_prograsp_probe.urdf")
CONFIG_NAME = "kinematics.yaml"
BASE_LINK, JAW_TIP_LINK = "PSM_base", "jaw_tip"

#: Default probe-tip frame in the jaw-tip frame: 20 mm ahead along the jaw z axis, aligned.
DEFAULT_PROBE_XYZ = (0.0, 0.0, 0.02)
DEFAULT_PROBE_RPY = (0.0, 0.0, 0.0)

PROBE_SCHEMA = {
    "xyz": config.Field(list, list(DEFAULT_PROBE_XYZ), "probe tip in the jaw-tip frame (m)",
                        low=-0.3, high=0.3, length=3),
    "rpy": config.Field(list, list(DEFAULT_PROBE_RPY), "probe frame roll/pitch/yaw in the jaw-tip frame (rad)",
                        low=-2.0 * math.pi, high=2.0 * math.pi, length=3),
}

POS_TOL = 1e-6  # m: an IK answer farther than this from the target is a failure
ROT_TOL = 1e-6  # rad


class IKError(ValueError):
    """No joint vector within the limits reaches the requested pose."""


def default_urdf_xml():
    """The URDF text that ``scripts/generate_psm_urdf.py`` writes to the shipped file."""
    return urdf_kdl.psm_urdf_xml(psm_model.DEFAULT_INSTRUMENT, DEFAULT_PROBE_XYZ, DEFAULT_PROBE_RPY)


def rotation_angle(rot_a, rot_b):
    """Angle (rad) of the rotation between two rotation matrices, accurate near zero."""
    rel = np.asarray(rot_a).T.dot(rot_b)
    sin_part = 0.5 * np.linalg.norm([rel[2, 1] - rel[1, 2], rel[0, 2] - rel[2, 0], rel[1, 0] - rel[0, 1]])
    return math.atan2(sin_part, 0.5 * (np.trace(rel) - 1.0))


def rotation_log(rot):
    """Rotation vector (axis * angle) of a rotation matrix, accurate for small angles."""
    vee = 0.5 * np.array([rot[2, 1] - rot[1, 2], rot[0, 2] - rot[2, 0], rot[1, 0] - rot[0, 1]])
    sin_angle = np.linalg.norm(vee)
    angle = math.atan2(sin_angle, 0.5 * (np.trace(rot) - 1.0))
    return vee * (angle / sin_angle) if sin_angle > 1e-300 else vee


def check_pose(pose, what="target pose"):
    """A finite (4, 4) homogeneous transform with an orthonormal rotation, else ValueError."""
    pose = np.asarray(pose, dtype=float)
    if pose.shape != (4, 4):
        raise ValueError("%s must be a 4x4 matrix, got shape %s" % (what, pose.shape))
    if not np.all(np.isfinite(pose)):
        raise ValueError("%s must be finite" % what)
    rot = pose[:3, :3]
    if np.abs(rot.T.dot(rot) - np.eye(3)).max() > 1e-6 or np.linalg.det(rot) < 0:
        raise ValueError("%s has a rotation part that is not a proper rotation matrix" % what)
    if np.abs(pose[3] - (0.0, 0.0, 0.0, 1.0)).max() > 0:
        raise ValueError("%s must have a last row of 0 0 0 1" % what)
    return pose


def _frame_to_matrix(frame):
    out = np.eye(4)
    for i in range(3):
        for j in range(3):
            out[i, j] = frame.M[i, j]
        out[i, 3] = frame.p[i]
    return out


def _matrix_to_frame(pose):
    rot = PyKDL.Rotation(*[float(v) for v in pose[:3, :3].ravel()])
    return PyKDL.Frame(rot, PyKDL.Vector(*[float(v) for v in pose[:3, 3]]))


def _jnt_array(values):
    out = PyKDL.JntArray(len(values))
    for i, v in enumerate(values):
        out[i] = float(v)
    return out


class _ChainSolver:
    """FK and limit-respecting position IK for one KDL chain."""

    def __init__(self, chain, lower, upper):
        self.chain = chain
        self.lower, self.upper = lower, upper
        self.fk = PyKDL.ChainFkSolverPos_recursive(chain)
        self._ik_vel = PyKDL.ChainIkSolverVel_pinv(chain)
        self._ik_jl = PyKDL.ChainIkSolverPos_NR_JL(chain, _jnt_array(lower), _jnt_array(upper),
                                                   self.fk, self._ik_vel, 200, 1e-10)
        self._ik_lma = PyKDL.ChainIkSolverPos_LMA(chain, 1e-11, 500)
        self._jac = PyKDL.ChainJntToJacSolver(chain)
        self._rng_seed = 20240601

    def pose(self, q):
        frame = PyKDL.Frame()
        self.fk.JntToCart(_jnt_array(q), frame)
        return _frame_to_matrix(frame)

    def jacobian(self, q):
        jac = PyKDL.Jacobian(len(q))
        self._jac.JntToJac(_jnt_array(q), jac)
        return np.array([[jac[i, j] for j in range(jac.columns())] for i in range(6)])

    def _errors(self, q, target):
        pose = self.pose(q)
        return (float(np.linalg.norm(pose[:3, 3] - target[:3, 3])),
                rotation_angle(pose[:3, :3], target[:3, :3]))

    def _into_limits(self, q):
        """Shift revolute joints by whole turns into the limits where that helps."""
        q = np.array(q)
        for i, kind in enumerate(psm_model.JOINT_TYPES):
            if kind != psm_model.REVOLUTE:
                continue
            for turn in (-2.0 * math.pi, 2.0 * math.pi):
                if not self.lower[i] <= q[i] <= self.upper[i] and self.lower[i] <= q[i] + turn <= self.upper[i]:
                    q[i] += turn
        return q

    def _polish(self, q, target, iterations=4):
        """A few Newton steps with an accurate error measure (KDL's own rotation error loses
        precision below about 1e-7 rad, so its solvers stop short of our tolerance)."""
        for _ in range(iterations):
            pose = self.pose(q)
            error = np.concatenate([target[:3, 3] - pose[:3, 3],
                                    rotation_log(target[:3, :3].dot(pose[:3, :3].T))])
            if np.abs(error).max() < 1e-13:
                break
            step = np.linalg.lstsq(self.jacobian(q), error, rcond=1e-10)[0]
            q = np.clip(q + step, self.lower, self.upper)
        return q

    def ik(self, target, q_seed, restarts=6):
        """Joint vector within the limits whose FK reaches ``target`` (4x4), else IKError."""
        target = check_pose(target)
        seed = np.clip(check_q(q_seed), self.lower, self.upper)
        goal = _matrix_to_frame(target)
        rng = np.random.default_rng(self._rng_seed)
        seeds = [seed] + [rng.uniform(self.lower, self.upper) for _ in range(restarts)]
        best = (math.inf, math.inf)
        for start in seeds:
            for solver in (self._ik_jl, self._ik_lma):
                out = PyKDL.JntArray(len(start))
                solver.CartToJnt(_jnt_array(start), goal, out)
                q = self._into_limits([out[i] for i in range(len(start))])
                if not (np.all(np.isfinite(q)) and np.all(q >= self.lower) and np.all(q <= self.upper)):
                    continue
                errors = self._errors(q, target)
                if errors[0] <= 1e-3 and errors[1] <= 1e-2:
                    q = self._polish(q, target)
                    errors = self._errors(q, target)
                if errors[0] <= POS_TOL and errors[1] <= ROT_TOL:
                    return q
                if errors[0] + errors[1] < best[0] + best[1]:
                    best = errors
        raise IKError(
            "pose unreachable within the joint limits: target position %s m, best IK attempt "
            "missed by %.3g m / %.3g rad (tolerance %g m / %g rad)"
            % (np.round(target[:3, 3], 6).tolist(), best[0], best[1], POS_TOL, ROT_TOL))


class PsmKinematics:
    """KDL forward and inverse kinematics of the jaw tip and of the gamma-probe tip.

    The probe-tip frame is ``probe_xyz`` (m) / ``probe_rpy`` (rad) in the jaw-tip frame: its
    origin is the probe tip and its +z axis the probe's viewing axis. The chain is the shipped
    URDF for the default instrument (the ProGrasp 420093), the URDF generated from
    ``psm_model.dh_table(instrument)`` for another one, or the URDF at ``urdf_path``.
    """

    def __init__(self, urdf_path=None, probe_xyz=DEFAULT_PROBE_XYZ, probe_rpy=DEFAULT_PROBE_RPY,
                 instrument=psm_model.DEFAULT_INSTRUMENT):
        self.instrument = psm_model.check_instrument(instrument)
        if urdf_path is None:
            if self.instrument == psm_model.DEFAULT_INSTRUMENT:
                urdf_path = paths.package_file(*URDF_FILE)
            else:
                urdf_path = urdf_kdl.psm_urdf_xml(self.instrument, DEFAULT_PROBE_XYZ, DEFAULT_PROBE_RPY)
        chain, names, lower, upper = urdf_kdl.chain_from_urdf(urdf_path, BASE_LINK, JAW_TIP_LINK)
        if tuple(names) != psm_model.JOINT_NAMES:
            raise urdf_kdl.UrdfChainError("URDF %s: chain %s -> %s has joints %s, expected %s"
                                          % (urdf_path, BASE_LINK, JAW_TIP_LINK, names,
                                             list(psm_model.JOINT_NAMES)))
        for name, values in (("probe_xyz", probe_xyz), ("probe_rpy", probe_rpy)):
            values = np.asarray(values, dtype=float)
            if values.shape != (3,) or not np.all(np.isfinite(values)):
                raise ValueError("%s must be 3 finite numbers, got %r" % (name, values.tolist()))
        self.joint_names = list(names)
        self.lower, self.upper = lower, upper
        self._probe = urdf_kdl.pose_matrix(np.asarray(probe_xyz, float), np.asarray(probe_rpy, float))
        self._jaw = _ChainSolver(chain, lower, upper)
        probe_chain = PyKDL.Chain(chain)
        probe_chain.addSegment(PyKDL.Segment("gamma_probe_tip", PyKDL.Joint("probe", PyKDL.Joint.Fixed),
                                             _matrix_to_frame(self._probe)))
        self._probe_solver = _ChainSolver(probe_chain, lower, upper)

    @classmethod
    def from_config(cls, path=None, instrument=psm_model.DEFAULT_INSTRUMENT, urdf_path=None):
        """Build from ``config/kinematics.yaml`` (or ``path``), section ``probe``."""
        if path is None:
            path = paths.config_file(CONFIG_NAME)
        probe = config.load_config(path, {"probe": PROBE_SCHEMA})["probe"]
        return cls(urdf_path, probe_xyz=probe["xyz"], probe_rpy=probe["rpy"], instrument=instrument)

    @property
    def probe_transform(self):
        """(4, 4) pose of the probe-tip frame in the jaw-tip frame (a copy)."""
        return self._probe.copy()

    def fk_jaw(self, q):
        """Jaw-tip pose (4, 4) in ``PSM_base``."""
        return self._jaw.pose(check_q(q))

    def probe_pose(self, q):
        """Probe-tip pose (4, 4) in ``PSM_base``."""
        return self._probe_solver.pose(check_q(q))

    def probe_tip_axis(self, q):
        """Probe tip position (3,) and unit viewing axis (3,) in ``PSM_base``."""
        pose = self.probe_pose(q)
        return pose[:3, 3].copy(), pose[:3, 2].copy()

    def jacobian_probe(self, q):
        """Geometric Jacobian (6, 6) of the probe tip (linear rows first), in ``PSM_base``."""
        return self._probe_solver.jacobian(check_q(q))

    def ik_jaw(self, T_target, q_seed):
        """Joints within the limits that put the jaw tip at ``T_target``; IKError if unreachable."""
        return self._jaw.ik(T_target, q_seed)

    def ik_probe(self, T_probe_target, q_seed):
        """Joints within the limits that put the probe tip at ``T_probe_target``; IKError if not."""
        return self._probe_solver.ik(T_probe_target, q_seed)
