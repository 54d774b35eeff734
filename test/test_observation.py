"""ObservationBuilder (robot side of a control cycle) and ProbeHistory."""
import numpy as np
import pytest
import torch

from dvrk_radioguide.robot import psm_model
from dvrk_radioguide.robot.batched_kinematics import BatchedPsmKinematics
from dvrk_radioguide.probe.cps_filter import BatchedCpsKalman
from dvrk_radioguide.robot.kinematics import PsmKinematics
from dvrk_radioguide.control.observation import ObservationBuilder, ObservationError, ProbeHistory

N = 5


@pytest.fixture(scope="module")
def kdl():
    return PsmKinematics.from_config()


@pytest.fixture(scope="module")
def kin(kdl):
    return BatchedPsmKinematics.from_kinematics(kdl)


def joints(seed, n=N):
    rng = np.random.default_rng(seed)
    span = psm_model.JOINT_UPPER - psm_model.JOINT_LOWER
    q = psm_model.JOINT_LOWER + span * (0.2 + 0.6 * rng.random((n, 6)))
    return torch.tensor(q, dtype=torch.float64)


def builder(kin, n=N, dt=0.1):
    return ObservationBuilder(kin, BatchedCpsKalman(n, q=2.0, measurement_variance=1.0), dt=dt)


def test_tip_and_axis_are_the_forward_kinematics(kin, kdl):
    ob = builder(kin)
    q0, q1 = joints(1), joints(2)
    obs0 = ob.reset(q0, torch.full((N,), 3.0, dtype=torch.float64))
    obs1 = ob.build(q1, torch.full((N,), 4.0, dtype=torch.float64))
    for q, obs in ((q0, obs0), (q1, obs1)):
        pose = kin.probe_pose(q)
        assert torch.allclose(obs.tip, pose[:, :3, 3], atol=1e-12)
        assert torch.allclose(obs.axis, pose[:, :3, 2], atol=1e-12)
        for i in range(N):  # and the KDL kinematics of one arm
            tip, axis = kdl.probe_tip_axis(q[i].numpy())
            np.testing.assert_allclose(obs.tip[i].numpy(), tip, atol=1e-9)
            np.testing.assert_allclose(obs.axis[i].numpy(), axis, atol=1e-9)
    assert obs1.q.shape == (N, 6) and obs1.tip.dtype == torch.float64


def test_velocity_step_counter_and_filter(kin):
    ob = builder(kin, dt=0.1)
    q0, q1, q2 = joints(3), joints(4), joints(5)
    readings = [torch.linspace(1.0, 5.0, N, dtype=torch.float64) * k for k in (1.0, 2.0, 3.0)]
    obs = ob.reset(q0, readings[0])
    assert torch.equal(obs.step, torch.zeros(N, dtype=torch.long))
    assert torch.equal(obs.qd, torch.zeros(N, 6, dtype=torch.float64))
    assert torch.equal(obs.cps_filtered, readings[0])
    ref = BatchedCpsKalman(N, q=2.0, measurement_variance=1.0)
    ref.reset(x0=readings[0])
    for k, q in ((1, q1), (2, q2)):
        prev = obs.q
        obs = ob.build(q, readings[k])
        assert torch.allclose(obs.qd, (q - prev) / 0.1)
        assert torch.equal(obs.step, torch.full((N,), k, dtype=torch.long))
        assert torch.allclose(obs.cps_filtered, ref.update(readings[k]))
        assert torch.equal(obs.cps_raw, readings[k])


def test_masked_reset_restarts_only_those_arms(kin):
    ob = builder(kin)
    cps = torch.full((N,), 2.0, dtype=torch.float64)
    ob.reset(joints(6), cps)
    ob.build(joints(7), cps * 2)
    before = ob.build(joints(8), cps * 3)
    mask = torch.tensor([True, False, True, False, False])
    q_new = joints(9)
    obs = ob.reset(q_new, cps * 10, mask)
    assert obs.step.tolist() == [0, 2, 0, 2, 2]
    assert torch.equal(obs.q[mask], q_new[mask]) and torch.equal(obs.q[~mask], before.q[~mask])
    assert torch.all(obs.qd[mask] == 0) and torch.equal(obs.qd[~mask], before.qd[~mask])
    assert torch.all(obs.cps_filtered[mask] == 20.0)
    nxt = ob.build(q_new, cps)
    assert nxt.step.tolist() == [1, 3, 1, 3, 3]
    # The reset arms' velocity is measured from their new start.
    assert torch.allclose(nxt.qd[mask], torch.zeros(2, 6, dtype=torch.float64))


def test_bad_input_is_a_clear_error(kin):
    ob = builder(kin)
    cps = torch.ones(N, dtype=torch.float64)
    with pytest.raises(ObservationError, match="before reset"):
        ob.build(joints(1), cps)
    with pytest.raises(ObservationError, match="q_measured must have shape"):
        ob.reset(joints(1)[:, :5], cps)
    with pytest.raises(ObservationError, match="cps_raw must have shape"):
        ob.reset(joints(1), cps[:3])
    ob.reset(joints(1), cps)
    bad = cps.clone()
    bad[3] = float("nan")
    with pytest.raises(ObservationError, match=r"not finite for arm\(s\) \[3\]"):
        ob.build(joints(2), bad)
    q = joints(2)
    q[0, 0] = float("inf")
    with pytest.raises(ValueError, match="finite"):
        ob.build(q, cps)
    with pytest.raises(ObservationError, match="dt"):
        ObservationBuilder(kin, BatchedCpsKalman(N, 2.0, 1.0), dt=0.0)


def test_history_ring_buffer_and_invalid_samples():
    h = ProbeHistory(2, 3)
    axis = torch.tensor([[0.0, 0.0, 1.0]] * 2, dtype=torch.float64)
    for k in range(5):
        tip = torch.full((2, 3), float(k), dtype=torch.float64)
        cps = torch.tensor([float(k), float("nan") if k == 4 else float(k)], dtype=torch.float64)
        h.append(tip, axis, cps, mask=torch.tensor([True, k % 2 == 0]))
    assert h.count.tolist() == [5, 3]
    # arm 0 kept the last three samples (2, 3, 4) in slots 2, 0, 1
    assert sorted(h.cps[0].tolist()) == [2.0, 3.0, 4.0] and h.valid[0].all()
    # arm 1 appended k = 0, 2, 4; the NaN at k = 4 is stored invalid (as zeros)
    assert h.valid[1].tolist() == [True, True, False]
    assert torch.isfinite(h.cps).all() and torch.isfinite(h.tip).all()
    assert h.n_valid().tolist() == [3, 2]
    h.reset(torch.tensor([True, False]))
    assert h.n_valid().tolist() == [0, 2] and h.count.tolist() == [0, 3]
    with pytest.raises(ObservationError, match="capacity"):
        ProbeHistory(2, 0)
