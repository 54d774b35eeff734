"""Batched torch kinematics against KDL: FK, probe pose, Jacobian and damped-least-squares IK."""
import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from dvrk_radioguide.robot import dh_kinematics, psm_model
from dvrk_radioguide.robot.batched_kinematics import BatchedPsmKinematics
from dvrk_radioguide.robot.kinematics import PsmKinematics


def random_q(rng, n):
    return rng.uniform(psm_model.JOINT_LOWER, psm_model.JOINT_UPPER, size=(n, 6))


def rot_angles(rot_a, rot_b):
    return np.linalg.norm(Rotation.from_matrix(np.einsum("nji,njk->nik", rot_a, rot_b)).as_rotvec(), axis=-1)


@pytest.fixture(scope="module")
def kdl():
    return PsmKinematics(probe_xyz=(0.005, -0.01, 0.025), probe_rpy=(0.2, -0.3, 0.4))


@pytest.fixture(scope="module")
def batched(kdl):
    return BatchedPsmKinematics.from_kinematics(kdl)


def test_from_kinematics_takes_probe_transform(kdl, batched):
    assert np.array_equal(batched.probe_transform, kdl.probe_transform)
    assert batched.dtype == torch.float64


def test_fk_matches_kdl(kdl, batched):
    q = random_q(np.random.default_rng(10), 1000)
    jaw = batched.fk_jaw(torch.from_numpy(q)).numpy()
    probe = batched.probe_pose(q).numpy()
    assert jaw.shape == (1000, 4, 4) and probe.shape == (1000, 4, 4)
    jaw_kdl = np.stack([kdl.fk_jaw(row) for row in q])
    probe_kdl = np.stack([kdl.probe_pose(row) for row in q])
    for got, ref in ((jaw, jaw_kdl), (probe, probe_kdl)):
        assert np.linalg.norm(got[:, :3, 3] - ref[:, :3, 3], axis=-1).max() < 1e-9
        assert rot_angles(got[:, :3, :3], ref[:, :3, :3]).max() < 1e-9
        assert np.array_equal(got[:, 3], np.tile([0.0, 0.0, 0.0, 1.0], (1000, 1)))


def test_other_instrument_matches_dh():
    q = random_q(np.random.default_rng(11), 50)
    lnd = BatchedPsmKinematics("LARGE_NEEDLE_DRIVER:400006")
    assert np.abs(lnd.fk_jaw(q).numpy() - dh_kinematics.fk_dh_batch(q, "LARGE_NEEDLE_DRIVER:400006")).max() < 1e-12


def test_probe_tip_axis(batched):
    q = random_q(np.random.default_rng(12), 20)
    pose = batched.probe_pose(q)
    tip, axis = batched.probe_tip_axis(q)
    assert torch.equal(tip, pose[:, :3, 3]) and torch.equal(axis, pose[:, :3, 2])
    assert torch.allclose(axis.norm(dim=-1), torch.ones(20, dtype=torch.float64), atol=1e-12)


def test_float32_close_to_float64(kdl):
    q = random_q(np.random.default_rng(13), 200)
    single = BatchedPsmKinematics.from_kinematics(kdl, dtype=torch.float32)
    double = BatchedPsmKinematics.from_kinematics(kdl)
    got = single.probe_pose(q)
    assert got.dtype == torch.float32
    assert np.abs(got.double().numpy() - double.probe_pose(q).numpy()).max() < 1e-5


def test_jacobian_matches_kdl_and_finite_differences(kdl, batched):
    q = random_q(np.random.default_rng(14), 100)
    jac = batched.jacobian_probe(q).numpy()
    assert jac.shape == (100, 6, 6)
    for row, got in zip(q, jac):
        assert np.abs(got - kdl.jacobian_probe(row)).max() < 1e-12
    step = 1e-6
    for i in range(6):
        dq = np.zeros(6)
        dq[i] = step
        ahead, behind = batched.probe_pose(q + dq).numpy(), batched.probe_pose(q - dq).numpy()
        linear = (ahead[:, :3, 3] - behind[:, :3, 3]) / (2 * step)
        omega = Rotation.from_matrix(np.einsum("nij,nkj->nik", ahead[:, :3, :3], behind[:, :3, :3])).as_rotvec()
        assert np.abs(linear - jac[:, :3, i]).max() < 1e-7
        assert np.abs(omega / (2 * step) - jac[:, 3:, i]).max() < 1e-7


def test_ik_round_trip(kdl, batched):
    rng = np.random.default_rng(15)
    q = random_q(rng, 300)
    targets = batched.probe_pose(q)
    seeds = np.clip(q + rng.normal(0.0, 0.1, q.shape), psm_model.JOINT_LOWER, psm_model.JOINT_UPPER)
    solution, ok = batched.ik_probe(targets, seeds)
    assert ok.dtype == torch.bool and bool(ok.all())
    solution = solution.numpy()
    assert psm_model.within_limits(solution).all()
    reached = np.stack([kdl.probe_pose(row) for row in solution])  # checked by KDL, not by itself
    targets = targets.numpy()
    assert np.linalg.norm(reached[:, :3, 3] - targets[:, :3, 3], axis=-1).max() < 1e-6
    assert rot_angles(reached[:, :3, :3], targets[:, :3, :3]).max() < 1e-6


def test_ik_flags_unreachable_and_keeps_limits(batched):
    rng = np.random.default_rng(16)
    q = random_q(rng, 4)
    targets = batched.probe_pose(q).clone()
    targets[1, 0, 3] += 1.0  # 1 m away
    targets[3, 2, 3] = 0.3  # above the RCM
    solution, ok = batched.ik_probe(targets, q + 0.05)
    assert ok.tolist() == [True, False, True, False]
    lower, upper = batched.lower, batched.upper
    assert bool(((solution >= lower) & (solution <= upper)).all())
    # the flagged rows really miss their targets
    reached = batched.probe_pose(solution)
    miss = (reached[:, :3, 3] - targets[:, :3, 3]).norm(dim=-1)
    assert bool((miss[~ok] > 1e-3).all())


def test_ik_zero_iterations_reports_seed_quality(batched):
    q = random_q(np.random.default_rng(17), 3)
    targets = batched.probe_pose(q)
    solution, ok = batched.ik_probe(targets, q, max_iters=0)
    assert bool(ok.all()) and torch.equal(solution, torch.from_numpy(q))
    _, ok = batched.ik_probe(targets, q + 0.1, max_iters=0)
    assert not bool(ok.any())


@pytest.mark.parametrize("bad", [np.zeros(6), np.zeros((2, 5)), np.array([[0.0, 0, np.nan, 0, 0, 0]])])
def test_rejects_bad_q(batched, bad):
    for call in (batched.fk_jaw, batched.probe_pose, batched.probe_tip_axis, batched.jacobian_probe):
        with pytest.raises(ValueError):
            call(bad)


def test_rejects_bad_ik_arguments(batched):
    q = np.tile(psm_model.HOME_JP, (2, 1))
    targets = batched.probe_pose(q)
    with pytest.raises(ValueError, match="T_target"):
        batched.ik_probe(targets[:, :3], q)
    with pytest.raises(ValueError, match="poses but q_seed"):
        batched.ik_probe(targets[:1], q)
    bad = targets.clone()
    bad[0, 0, 0] = float("nan")
    with pytest.raises(ValueError, match="finite"):
        batched.ik_probe(bad, q)


def test_rejects_bad_construction():
    with pytest.raises(ValueError):
        BatchedPsmKinematics(dtype=torch.int64)
    with pytest.raises(ValueError):
        BatchedPsmKinematics(probe_transform=np.eye(3))
    with pytest.raises(ValueError, match="unknown instrument"):
        BatchedPsmKinematics("NO_SUCH_TOOL:1")


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_cuda_matches_cpu(batched, kdl):
    q = random_q(np.random.default_rng(18), 64)
    gpu = BatchedPsmKinematics.from_kinematics(kdl, device="cuda")
    assert np.abs(gpu.probe_pose(q).cpu().numpy() - batched.probe_pose(q).numpy()).max() < 1e-12
    solution, ok = gpu.ik_probe(gpu.probe_pose(q), q + 0.05)
    assert solution.device.type == "cuda" and bool(ok.all())
