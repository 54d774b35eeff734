"""Batched PSM kinematics on torch: FK, probe Jacobian and damped-least-squares IK.

Used by the controller (batch 1) and by the simulator (thousands of arms at once), so every
operation is vectorised over the batch and the number of torch calls per step is kept small:
the chain is ``F0 J1(q1) F1 ... J6(q6) F6`` (``dh_kinematics.split_chain``), and each factor
``J_i(q_i) F_i`` is ``K0 + cos(q) Kc + sin(q) Ks + q Kq`` with constant matrices, built for all
six joints in one matrix product.
"""

import numpy as np
import torch

from . import dh_kinematics, psm_model


def _as_batch(value, shape_tail, what, dtype, device):
    tensor = torch.as_tensor(value, dtype=dtype, device=device)
    if tensor.dim() != len(shape_tail) + 1 or tuple(tensor.shape[1:]) != shape_tail:
        raise ValueError("%s must have shape (N, %s), got %s"
                         % (what, ", ".join(str(n) for n in shape_tail), tuple(tensor.shape)))
    if not bool(torch.isfinite(tensor).all()):
        raise ValueError("%s must be finite (found NaN or inf)" % what)
    return tensor


_VEE_INDEX = torch.tensor([7, 2, 3])


def _rotation_log(rot):
    """Rotation vectors (N, 3) of rotation matrices (N, 3, 3), accurate for small angles.

    Near a half turn the axis is poorly defined by the skew part; the vector then keeps the
    skew direction, so an IK step still moves away from it (and convergence is checked anyway).
    """
    # the skew part's three entries, (2,1) - (1,2), (0,2) - (2,0), (1,0) - (0,1), by one
    # subtraction and one gather (the same values as three subtractions, fewer torch calls)
    skew = (rot - rot.transpose(1, 2)).reshape(rot.shape[0], 9)
    vee = 0.5 * skew.index_select(1, _VEE_INDEX.to(rot.device))
    sin_angle = vee.norm(dim=-1)
    cos_angle = 0.5 * (rot[:, 0, 0] + rot[:, 1, 1] + rot[:, 2, 2] - 1.0)
    angle = torch.atan2(sin_angle, cos_angle)
    scale = torch.where(sin_angle > 1e-12, angle / sin_angle.clamp_min(1e-12), torch.ones_like(angle))
    return vee * scale.unsqueeze(-1)


class BatchedPsmKinematics:
    """Jaw-tip and probe-tip kinematics for batches of joint vectors (N, 6).

    ``probe_transform`` is the (4, 4) probe-tip pose in the jaw-tip frame (identity if None).
    """

    def __init__(self, instrument=psm_model.DEFAULT_INSTRUMENT, probe_transform=None,
                 dtype=torch.float64, device="cpu"):
        if dtype not in (torch.float64, torch.float32):
            raise ValueError("dtype must be torch.float64 or torch.float32, got %s" % (dtype,))
        self.dtype, self.device = dtype, torch.device(device)
        self.instrument = instrument
        frames = dh_kinematics.split_chain(instrument)
        if probe_transform is None:
            probe_transform = np.eye(4)
        probe_transform = np.asarray(probe_transform, dtype=float)
        if probe_transform.shape != (4, 4) or not np.all(np.isfinite(probe_transform)):
            raise ValueError("probe_transform must be a finite 4x4 matrix")
        self._probe_np = probe_transform.copy()
        # Coefficients of each joint factor J_i(q) F_i in (1, cos q, sin q, q); F0 folded into J1.
        coeffs = np.zeros((psm_model.N_JOINTS, 4, 4, 4))
        for i, kind in enumerate(psm_model.JOINT_TYPES):
            head, tail = (frames[0] if i == 0 else np.eye(4)), frames[i + 1]
            if kind == psm_model.REVOLUTE:
                const, cos_part, sin_part = np.diag([0.0, 0.0, 1.0, 1.0]), np.zeros((4, 4)), np.zeros((4, 4))
                cos_part[0, 0] = cos_part[1, 1] = 1.0
                sin_part[0, 1], sin_part[1, 0] = -1.0, 1.0
                parts = (const, cos_part, sin_part, np.zeros((4, 4)))
            else:
                lin = np.zeros((4, 4))
                lin[2, 3] = 1.0
                parts = (np.eye(4), np.zeros((4, 4)), np.zeros((4, 4)), lin)
            for k, part in enumerate(parts):
                coeffs[i, k] = head.dot(part).dot(tail)
        self._coeffs = torch.as_tensor(coeffs.reshape(psm_model.N_JOINTS, 4, 16), dtype=dtype, device=self.device)
        self._base = torch.as_tensor(frames[0], dtype=dtype, device=self.device)
        self._probe = torch.as_tensor(probe_transform, dtype=dtype, device=self.device)
        self._revolute = torch.tensor([k == psm_model.REVOLUTE for k in psm_model.JOINT_TYPES], device=self.device)
        self._revolute_b = self._revolute.view(1, 6, 1)
        self._revolute_f = self._revolute_b.to(dtype)
        self.lower = torch.as_tensor(psm_model.JOINT_LOWER, dtype=dtype, device=self.device)
        self.upper = torch.as_tensor(psm_model.JOINT_UPPER, dtype=dtype, device=self.device)

    @classmethod
    def from_kinematics(cls, psm_kinematics, dtype=torch.float64, device="cpu"):
        """The same instrument and probe transform as a ``PsmKinematics``."""
        return cls(psm_kinematics.instrument, psm_kinematics.probe_transform, dtype=dtype, device=device)

    @property
    def probe_transform(self):
        return self._probe_np.copy()

    # -- forward kinematics -------------------------------------------------------------------

    def _check_q(self, q):
        return _as_batch(q, (psm_model.N_JOINTS,), "joint array q", self.dtype, self.device)

    def _factors(self, q):
        """The six joint factors (N, 6, 4, 4)."""
        features = torch.stack([torch.ones_like(q), torch.cos(q), torch.sin(q), q], dim=-1)
        # One bmm over the joints ((6, N, 4) x (6, 4, 16)): what einsum("njk,jkm->njm") runs
        # inside, to the bit (test_fast_paths), without its set-up (3x faster at N = 1, 1.2x at
        # N = 4096); a broadcast matmul is 10x slower on CPU at N = 4096 (measured).
        return torch.bmm(features.transpose(0, 1), self._coeffs).transpose(0, 1).reshape(q.shape[0], 6, 4, 4)

    def _chain(self, q):
        """Jaw-tip poses (N, 4, 4) and the frames before each joint (list of six (N, 4, 4))."""
        factors = self._factors(q)
        before = [self._base.expand(q.shape[0], 4, 4)]
        pose = factors[:, 0]
        for i in range(1, psm_model.N_JOINTS):
            before.append(pose)
            pose = torch.matmul(pose, factors[:, i])
        return pose, before

    def fk_jaw(self, q):
        """Jaw-tip poses (N, 4, 4) in ``PSM_base``."""
        return self._chain(self._check_q(q))[0]

    def probe_pose(self, q):
        """Probe-tip poses (N, 4, 4) in ``PSM_base``."""
        return torch.matmul(self.fk_jaw(q), self._probe)

    def probe_tip_axis(self, q):
        """Probe tip positions (N, 3) and unit viewing axes (N, 3)."""
        pose = self.probe_pose(q)
        return pose[:, :3, 3], pose[:, :3, 2]

    # -- Jacobian -----------------------------------------------------------------------------

    def _probe_pose_jacobian(self, q):
        jaw, before = self._chain(q)
        probe = torch.matmul(jaw, self._probe)
        # Joint i turns about (or slides along) the z axis of the frame just before its motion,
        # before[i]; that frame gives both the axis and a point on it.
        frames = torch.stack(before, dim=1)  # (N, 6, 4, 4)
        axes = frames[:, :, :3, 2]
        origins = frames[:, :, :3, 3]
        tip = probe[:, :3, 3].unsqueeze(1)
        linear = torch.where(self._revolute_b, torch.cross(axes, tip - origins, dim=-1), axes)
        angular = axes * self._revolute_f
        return probe, torch.cat([linear, angular], dim=-1).transpose(1, 2)

    def jacobian_probe(self, q):
        """Geometric Jacobians (N, 6, 6) of the probe tip in ``PSM_base`` (linear rows first)."""
        return self._probe_pose_jacobian(self._check_q(q))[1]

    # -- inverse kinematics -------------------------------------------------------------------

    def ik_probe(self, T_target, q_seed, max_iters=50, pos_tol=1e-6, rot_tol=1e-6, damping=1e-3):
        """Damped least squares for probe-tip poses ``T_target`` (N, 4, 4) from ``q_seed`` (N, 6).

        Every iterate is clamped to the joint limits. Returns ``(q, ok)``: ``ok[n]`` is True only
        where the probe pose of ``q[n]`` is within ``pos_tol`` (m) and ``rot_tol`` (rad) of the
        target; elsewhere ``q[n]`` is the last iterate and must not be used as a solution.
        """
        target = _as_batch(T_target, (4, 4), "target poses T_target", self.dtype, self.device)
        q = self._check_q(q_seed)
        if target.shape[0] != q.shape[0]:
            raise ValueError("T_target has %d poses but q_seed has %d rows" % (target.shape[0], q.shape[0]))
        if int(max_iters) < 0 or not damping >= 0.0:
            raise ValueError("max_iters must be >= 0 and damping >= 0")
        q = torch.max(torch.min(q, self.upper), self.lower)
        eye = torch.eye(6, dtype=self.dtype, device=self.device) * float(damping) ** 2
        target_rot = target[:, :3, :3]
        target_pos = target[:, :3, 3]
        max_step = 0.5  # rad or m per iteration and joint: keeps far-off starts from jumping
        ok = torch.zeros(q.shape[0], dtype=torch.bool, device=self.device)
        for iteration in range(int(max_iters) + 1):
            pose, jac = self._probe_pose_jacobian(q)
            err_pos = target_pos - pose[:, :3, 3]
            err_rot = _rotation_log(torch.matmul(target_rot, pose[:, :3, :3].transpose(1, 2)))
            ok = (err_pos.norm(dim=-1) <= pos_tol) & (err_rot.norm(dim=-1) <= rot_tol)
            if iteration == max_iters or bool(ok.all()):
                break
            error = torch.cat([err_pos, err_rot], dim=-1).unsqueeze(-1)
            jjt = torch.matmul(jac, jac.transpose(1, 2)) + eye
            step = torch.matmul(jac.transpose(1, 2), torch.linalg.solve(jjt, error)).squeeze(-1)
            step = step.clamp(-max_step, max_step) * (~ok).unsqueeze(-1).to(step.dtype)
            q = torch.max(torch.min(q + step, self.upper), self.lower)
        return q, ok
