"""The batched simulator: same physics as the mock PSM and the probe model, seeded, masked resets."""
import numpy as np
import pytest
import torch
import yaml

from dvrk_radioguide import paths
from dvrk_radioguide.robot import psm_model
from dvrk_radioguide.probe.counting_noise import NoiseModel
from dvrk_radioguide.robot.joint_model import ServoJointModel, interpolate_setpoints
from dvrk_radioguide.robot.kinematics import PsmKinematics
from dvrk_radioguide.probe.probe_model import ProbeParams, expected_cps
from dvrk_radioguide.sim.simulator import BatchedSimulator, SimulatorError, default_kinematics, load_joint_model

TARGET = np.array([0.02, -0.01, -0.17])


@pytest.fixture(scope="module")
def kdl():
    return PsmKinematics.from_config()


def fixed_targets(k):
    return torch.as_tensor(np.tile(TARGET, (k, 1)))


def make_sim(n=8, noise=None, seed=0, dtype=torch.float64, **kw):
    return BatchedSimulator(n, noise=NoiseModel("none") if noise is None else noise, seed=seed,
                            target_sampler=fixed_targets, dtype=dtype, **kw)


def random_setpoints(rng, q, scale=0.02):
    """Small moves (well inside the tracking tolerance) from q, kept inside the joint limits."""
    step = rng.uniform(-scale, scale, size=tuple(q.shape))
    return torch.as_tensor(np.clip(q.numpy() + step, psm_model.JOINT_LOWER + 0.05, psm_model.JOINT_UPPER - 0.05))


def test_kinematics_of_the_simulator_equal_kdl(kdl):
    sim = make_sim(16)
    rng = np.random.default_rng(1)
    q, _ = sim.reset()
    for _ in range(5):
        q, _, info = sim.step(random_setpoints(rng, q, 0.05))
        for i in range(sim.n):
            tip, axis = kdl.probe_tip_axis(q[i].numpy())
            assert np.abs(info["tip"][i].numpy() - tip).max() < 1e-6
            assert np.abs(info["axis"][i].numpy() - axis).max() < 1e-6
            assert abs(info["distance_mm"][i].item() - 1000.0 * np.linalg.norm(TARGET - tip)) < 1e-3


def test_noise_free_readings_equal_the_probe_model(kdl):
    params = ProbeParams(r_mm=4.0, activity_scale=2.0)
    sim = make_sim(6, probe_params=params)
    rng = np.random.default_rng(2)
    q, cps = sim.reset()
    for _ in range(4):
        q, cps, info = sim.step(random_setpoints(rng, q, 0.05))
        for i in range(sim.n):
            tip, axis = kdl.probe_tip_axis(q[i].numpy())
            expected = expected_cps(tip, axis, TARGET, params)
            assert cps[i].item() == pytest.approx(expected, rel=1e-9)
            assert info["cps_expected"][i].item() == pytest.approx(expected, rel=1e-9)


def test_joint_model_is_the_mock_psm_one():
    with open(paths.config_file("mock_psm.yaml")) as stream:
        section = yaml.safe_load(stream)["joint_model"]
    sim = make_sim(2)
    assert type(sim.joint_model) is ServoJointModel
    assert type(load_joint_model()) is ServoJointModel
    assert sim.joint_model.bandwidth_hz == section["bandwidth_hz"]
    assert sim.joint_model.latency_s == section["latency_s"]
    assert sim.joint_model.dt == section["dt"]
    assert sim.ticks * sim.joint_model.dt == pytest.approx(0.1)


def test_one_step_is_ten_interpolated_servo_ticks():
    sim = make_sim(3)
    q0, _ = sim.reset()
    reference = ServoJointModel(sim.joint_model.bandwidth_hz, sim.joint_model.latency_s, sim.joint_model.dt)
    reference.reset(q0.clone())
    rng = np.random.default_rng(3)
    command = q0.clone()
    for _ in range(4):
        goal = random_setpoints(rng, command, 0.1)
        for setpoint in interpolate_setpoints(command, goal, 10):
            expected = reference.step(setpoint)
        q, _, _ = sim.step(goal)
        assert torch.equal(q, expected)
        command = goal
    # The arm lags behind a moving setpoint, so the simulator really is filtering.
    assert (q - command).abs().max() > 1e-4


def test_seeded_readings_are_reproducible():
    def run(seed):
        sim = make_sim(32, noise=NoiseModel("poisson", dwell_s=0.1), seed=seed)
        q, c = sim.reset()
        readings = [c]
        for k in range(5):
            q, c, _ = sim.step(q + 0.002)
            readings.append(c)
        return torch.stack(readings)

    first, again, other = run(7), run(7), run(8)
    assert torch.equal(first, again)
    assert not torch.equal(first, other)
    # Poisson readings at a 0.1 s dwell are whole counts / 0.1 s.
    assert torch.allclose(first * 0.1, torch.round(first * 0.1), atol=1e-9)


def test_masked_reset_touches_only_the_masked_arms():
    sim = make_sim(4, noise=NoiseModel("poisson"), seed=3)
    q, cps = sim.reset()
    for _ in range(3):
        q, cps, _ = sim.step(q + torch.tensor([0.01, -0.01, 0.003, 0.0, 0.02, 0.0], dtype=torch.float64))
    before_q, before_cps, before_t = q.clone(), cps.clone(), sim.target.clone()
    mask = torch.tensor([False, True, False, True])
    new = torch.as_tensor(np.tile([0.0, 0.03, -0.2], (4, 1)))
    q2, cps2 = sim.reset(mask=mask, targets=new)
    start = torch.as_tensor(psm_model.HOME_JP)
    for i in range(4):
        if mask[i]:
            assert torch.allclose(q2[i], start)
            assert torch.allclose(sim.target[i], new[i])
        else:
            assert torch.equal(q2[i], before_q[i])
            assert torch.equal(cps2[i], before_cps[i])
            assert torch.equal(sim.target[i], before_t[i])
    # The reset arms hold still at the start pose: a step to it leaves them there.
    q3, _, info = sim.step(torch.where(mask[:, None], start.expand(4, 6), q2))
    assert torch.allclose(q3[mask], start.expand(2, 6), atol=1e-12)
    assert not info["fault"].any()


def test_masked_reset_draws_from_the_target_sampler_in_order():
    drawn = []

    def sampler(k):
        rows = torch.as_tensor([[0.001 * (len(drawn) + i), 0.0, -0.2] for i in range(k)])
        drawn.extend(range(k))
        return rows

    sim = BatchedSimulator(5, noise=NoiseModel("none"), target_sampler=sampler)
    sim.reset()
    sim.reset(mask=torch.tensor([False, True, False, False, True]))
    assert sim.target[:, 0].tolist() == pytest.approx([0.0, 0.005, 0.002, 0.003, 0.006])


def test_tracking_fault_is_reported_per_arm():
    sim = make_sim(3)
    q, _ = sim.reset()
    jump = q.clone()
    # 0.1 m of insertion in one 0.1 s cycle: 1 m/s, so the arm lags the streamed setpoints by
    # about 26 mm (16 ms time constant + 10 ms delay), beyond the 20 mm tracking tolerance.
    jump[1, 2] += 0.1
    _, _, info = sim.step(jump)
    assert info["fault"].tolist() == [False, True, False]
    sim.reset(mask=torch.tensor([False, True, False]))
    assert not sim.fault.any()


def test_float32_option():
    sim = BatchedSimulator(4, kinematics=default_kinematics(torch.float32), noise=NoiseModel("paper"),
                           target_sampler=fixed_targets, dtype=torch.float32)
    q, cps = sim.reset()
    q, cps, info = sim.step(q + 0.001)
    assert q.dtype == torch.float32 and cps.dtype == torch.float32 and info["distance_mm"].dtype == torch.float32
    with pytest.raises(SimulatorError, match="kinematics are"):
        BatchedSimulator(4, kinematics=default_kinematics(torch.float64), dtype=torch.float32)


def test_bad_input_is_refused_with_a_clear_error():
    sim = make_sim(2)
    with pytest.raises(SimulatorError, match="reset"):
        sim.step(torch.zeros(2, 6, dtype=torch.float64))
    q, _ = sim.reset()
    with pytest.raises(SimulatorError, match="q_setpoint must have shape"):
        sim.step(torch.zeros(3, 6))
    bad = q.clone()
    bad[0, 2] = float("nan")
    with pytest.raises(SimulatorError, match="finite"):
        sim.step(bad)
    with pytest.raises(SimulatorError, match="mask"):
        sim.reset(mask=torch.tensor([1, 0]))
    with pytest.raises(SimulatorError, match="n >= 1"):
        BatchedSimulator(0)
    with pytest.raises(SimulatorError, match="outside the joint limits"):
        BatchedSimulator(1, q_start=[0.0, 0.0, 0.3, 0.0, 0.0, 0.0])
    no_targets = BatchedSimulator(1, noise=NoiseModel("none"))
    with pytest.raises(SimulatorError, match="needs targets"):
        no_targets.reset()
    if not torch.cuda.is_available():
        with pytest.raises(SimulatorError, match="CUDA"):
            BatchedSimulator(1, device="cuda")
