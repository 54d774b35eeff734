"""Tests of the PSM joint model: servo tracking (numpy and torch) and move_jp trajectories."""
import math

import numpy as np
import pytest
import torch

from dvrk_radioguide.robot import psm_model
from dvrk_radioguide.config import load_yaml, validate_section
from dvrk_radioguide.paths import package_file
from dvrk_radioguide.robot.joint_model import (
    DEFAULT_BANDWIDTH_HZ, DEFAULT_DT, DEFAULT_LATENCY_S, JOINT_MODEL_SCHEMA, MoveJpTrajectory, ServoJointModel,
    interpolate_setpoints,
)

HOME = psm_model.HOME_JP
TOL = psm_model.SERVO_TRACKING_TOLERANCE


def batch(q, n):
    return np.tile(np.asarray(q, dtype=float), (n, 1))


def random_poses(rng, n, margin=0.05):
    span = psm_model.JOINT_UPPER - psm_model.JOINT_LOWER
    return psm_model.JOINT_LOWER + span * (margin + (1 - 2 * margin) * rng.random((n, 6)))


# -- ServoJointModel --------------------------------------------------------------------------
def test_parameters_follow_the_exact_discretisation():
    model = ServoJointModel(bandwidth_hz=5.0, latency_s=0.03, dt=0.01)
    assert model.alpha == pytest.approx(1 - math.exp(-2 * math.pi * 5.0 * 0.01))
    assert model.delay_ticks == 3
    assert ServoJointModel(10.0, 0.014, 0.01).delay_ticks == 1  # rounded to whole ticks
    assert ServoJointModel(10.0, 0.0, 0.01).delay_ticks == 0


@pytest.mark.parametrize("kwargs", [
    dict(bandwidth_hz=0.0), dict(bandwidth_hz=float("nan")), dict(dt=-0.01), dict(latency_s=-0.1),
    dict(latency_s=float("inf")), dict(lower=psm_model.JOINT_UPPER, upper=psm_model.JOINT_LOWER),
    dict(tracking_tolerance=np.zeros(6)), dict(lower=np.zeros(5)),
])
def test_bad_parameters_are_rejected(kwargs):
    with pytest.raises(ValueError):
        ServoJointModel(**dict(dict(bandwidth_hz=10.0, latency_s=0.01, dt=0.01), **kwargs))


@pytest.mark.parametrize("latency_ticks", [0, 1, 3])
def test_step_response_is_delayed_first_order(latency_ticks):
    dt = 0.01
    model = ServoJointModel(bandwidth_hz=8.0, latency_s=latency_ticks * dt, dt=dt)
    q0 = batch(HOME, 2)
    model.reset(q0)
    step = np.array([0.05, -0.04, 0.005, 0.1, -0.1, 0.2])
    target = q0 + step
    a = model.alpha
    for k in range(1, 15):
        q = model.step(target)
        moved = max(k - latency_ticks, 0)
        np.testing.assert_allclose(q, q0 + step * (1 - (1 - a) ** moved), atol=1e-12)
    assert not model.fault.any()


def test_defaults_settle_a_small_step_within_a_few_tens_of_ms():
    model = ServoJointModel(DEFAULT_BANDWIDTH_HZ, DEFAULT_LATENCY_S, DEFAULT_DT)
    model.reset(batch(HOME, 1))
    target = batch(HOME + np.array([0.02, 0.02, 0.002, 0.02, 0.02, 0.02]), 1)
    ticks = 0
    while True:
        ticks += 1
        q = model.step(target)
        if np.all(np.abs(q - target) <= 0.05 * np.abs(target - HOME)):
            break
    settle_s = ticks * DEFAULT_DT
    assert 0.02 <= settle_s <= 0.08


def test_velocity_is_the_finite_difference_and_zero_after_reset():
    model = ServoJointModel(10.0, 0.0, 0.01)
    model.reset(batch(HOME, 3))
    np.testing.assert_array_equal(model.velocity, np.zeros((3, 6)))
    before = model.position
    after = model.step(batch(HOME + 0.01, 3))
    np.testing.assert_allclose(model.velocity, (after - before) / 0.01)
    assert np.all(model.velocity > 0)


def test_setpoints_are_clipped_to_the_joint_limits():
    model = ServoJointModel(10.0, 0.01, 0.01)
    start = HOME.copy()
    start[2] = psm_model.JOINT_UPPER[2] - 0.005
    start[0] = psm_model.JOINT_LOWER[0] + 0.01
    model.reset(batch(start, 1))
    wild = start.copy()
    wild[2] += 1.0  # 1 m past the insertion limit
    wild[0] -= 5.0
    for _ in range(100):
        q = model.step(batch(wild, 1))
    assert not model.fault.any()  # the clipped setpoint is close, so no tracking error
    assert model.setpoint[0, 2] == psm_model.JOINT_UPPER[2]
    assert model.setpoint[0, 0] == psm_model.JOINT_LOWER[0]
    assert np.all(q >= psm_model.JOINT_LOWER) and np.all(q <= psm_model.JOINT_UPPER)
    assert q[0, 2] == pytest.approx(psm_model.JOINT_UPPER[2], abs=1e-9)


def test_reset_clips_the_state_to_the_limits():
    model = ServoJointModel()
    model.reset(batch(psm_model.JOINT_UPPER + 0.1, 2))
    np.testing.assert_array_equal(model.position, batch(psm_model.JOINT_UPPER, 2))


def test_a_far_setpoint_faults_only_that_arm_and_the_arm_then_holds():
    model = ServoJointModel(10.0, 0.01, 0.01)
    q0 = batch(HOME, 3)
    model.reset(q0)
    target = q0.copy()
    target[1, 0] += math.radians(25)  # arm 1: yaw beyond the 20 deg tolerance
    target[2, 2] += 0.9 * TOL[2]      # arm 2: insertion just within tolerance
    model.step(target)
    np.testing.assert_array_equal(model.fault, [False, True, False])
    np.testing.assert_array_equal(model.fault_joints[1], [True, False, False, False, False, False])
    assert not model.fault_joints[[0, 2]].any()
    held = model.position[1].copy()
    for _ in range(20):
        model.step(target)
    np.testing.assert_array_equal(model.position[1], held)
    np.testing.assert_array_equal(model.velocity[1], np.zeros(6))
    np.testing.assert_array_equal(model.fault, [False, True, False])  # sticky
    assert model.position[2, 2] == pytest.approx(target[2, 2], abs=1e-4)
    # Recovery: re-initialise arm 1 only; arm 2 keeps its state.
    keep = model.position[2].copy()
    model.reset(model.position.copy(), mask=np.array([False, True, False]))
    np.testing.assert_array_equal(model.fault, [False, False, False])
    assert not model.fault_joints.any()
    np.testing.assert_array_equal(model.position[2], keep)


def test_each_joint_has_its_own_tolerance():
    for joint in range(6):
        model = ServoJointModel(10.0, 0.01, 0.01)
        model.reset(batch(HOME, 2))
        target = batch(HOME, 2)
        target[0, joint] += 0.95 * TOL[joint]
        target[1, joint] += 1.05 * TOL[joint]
        model.step(target)
        np.testing.assert_array_equal(model.fault, [False, True])
        np.testing.assert_array_equal(np.flatnonzero(model.fault_joints[1]), [joint])


def test_masked_reset_restarts_the_delay_line_of_the_masked_arms_only():
    model = ServoJointModel(10.0, 0.02, 0.01)  # two ticks of delay
    q0 = batch(HOME, 2)
    model.reset(q0)
    target = q0 + 0.01
    model.step(target)
    model.step(target)
    new = q0 - 0.01
    model.reset(new, mask=np.array([True, False]))
    q = model.step(target)
    np.testing.assert_array_equal(q[0], new[0])  # arm 0 starts again from rest: still delayed
    assert np.all(q[1] > q0[1])                   # arm 1 carries on


def test_bad_inputs_raise_clear_errors():
    model = ServoJointModel()
    with pytest.raises(RuntimeError):
        model.step(batch(HOME, 1))
    with pytest.raises(ValueError):
        model.reset(HOME.copy())  # not (N, 6)
    with pytest.raises(ValueError):
        model.reset(batch(HOME, 1).astype(int))
    model.reset(batch(HOME, 2))
    with pytest.raises(ValueError):
        model.step(batch(HOME, 3))
    bad = batch(HOME, 2)
    bad[1, 3] = np.nan
    with pytest.raises(ValueError):
        model.step(bad)
    with pytest.raises(TypeError):
        model.step(torch.zeros(2, 6, dtype=torch.float64))
    with pytest.raises(ValueError):
        model.step(batch(HOME, 2).astype(np.float32))
    with pytest.raises(ValueError):
        model.reset(batch(HOME, 2), mask=np.array([1, 0]))


def test_torch_and_numpy_agree_on_a_random_batch():
    rng = np.random.default_rng(7)
    q0 = random_poses(rng, 64)
    targets = [q0 + rng.normal(0.0, 0.2, size=q0.shape) * TOL for _ in range(30)]
    targets[5][3] += 3 * TOL  # make one arm fault on the way
    np_model, th_model = ServoJointModel(), ServoJointModel()
    np_model.reset(q0)
    th_model.reset(torch.tensor(q0))
    for target in targets:
        q_np = np_model.step(target)
        q_th = th_model.step(torch.tensor(target))
        np.testing.assert_allclose(q_th.numpy(), q_np, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(th_model.fault.numpy(), np_model.fault)
    np.testing.assert_array_equal(th_model.fault_joints.numpy(), np_model.fault_joints)
    np.testing.assert_allclose(th_model.velocity.numpy(), np_model.velocity, atol=1e-9)
    assert np_model.fault[3] and np_model.fault.sum() >= 1


def test_interpolate_setpoints_values_and_shapes():
    q_from = np.zeros((2, 6))
    q_to = np.ones((2, 6))
    steps = interpolate_setpoints(q_from, q_to, 4)
    assert steps.shape == (4, 2, 6)
    np.testing.assert_allclose(steps[:, 0, 0], [0.25, 0.5, 0.75, 1.0])
    np.testing.assert_array_equal(steps[-1], q_to)
    th = interpolate_setpoints(torch.zeros(3, 6), torch.ones(3, 6), 10)
    assert tuple(th.shape) == (10, 3, 6) and th.dtype == torch.float32
    with pytest.raises(ValueError):
        interpolate_setpoints(q_from, q_to, 0)
    with pytest.raises(ValueError):
        interpolate_setpoints(q_from, np.ones((3, 6)), 2)


def test_simulator_pattern_batched_torch_ten_ticks_per_decision():
    """The simulator's use: thousands of arms, 0.1 s decisions, 10 interpolated ticks of 0.01 s."""
    rng = np.random.default_rng(11)
    n = 2000
    q = torch.tensor(random_poses(rng, n, margin=0.2), dtype=torch.float32)
    model = ServoJointModel(DEFAULT_BANDWIDTH_HZ, DEFAULT_LATENCY_S, 0.01)
    model.reset(q)
    single = ServoJointModel(DEFAULT_BANDWIDTH_HZ, DEFAULT_LATENCY_S, 0.01)
    single.reset(q[:1].double().numpy())
    step_size = torch.tensor([0.05, 0.05, 0.005, 0.1, 0.1, 0.1], dtype=torch.float32)
    decision = q
    for _ in range(8):
        previous = decision
        noise = torch.tensor(rng.uniform(-1, 1, size=(n, 6)), dtype=torch.float32)
        decision = previous + noise * step_size
        for setpoint in interpolate_setpoints(previous, decision, 10):
            measured = model.step(setpoint)
            single.step(setpoint[:1].double().numpy())
    assert tuple(measured.shape) == (n, 6)
    assert not bool(model.fault.any())  # 0.1 s moves of this size are tracked well within tolerance
    # The lag behind a ramp of at most d per tick is at most d (delay_ticks + 1/alpha): about a
    # third of a decision step here, so an arm is where it was told to be within ~30 ms.
    per_tick = step_size / 10
    bound = per_tick * (model.delay_ticks + 1.0 / model.alpha)
    lag = abs(measured - decision)
    assert bool((lag <= bound + 1e-6).all())
    assert bool((lag.max(0).values > 0.5 * bound).all())  # the bound is not vacuous
    # One arm of the batch behaves like a batch of one.
    np.testing.assert_allclose(measured[0].double().numpy(), single.position[0], atol=1e-5)


def test_config_file_documents_the_defaults():
    section = validate_section(load_yaml(package_file("config", "mock_psm.yaml")).get("joint_model"),
                               JOINT_MODEL_SCHEMA, "mock_psm.yaml: joint_model")
    assert section == {"bandwidth_hz": DEFAULT_BANDWIDTH_HZ, "latency_s": DEFAULT_LATENCY_S, "dt": DEFAULT_DT}
    model = ServoJointModel.from_config(section)
    assert (model.bandwidth_hz, model.latency_s, model.dt) == (10.0, 0.01, 0.01)


# -- MoveJpTrajectory ---------------------------------------------------------------------------
def sampled(traj, h=1e-4):
    times = np.arange(0.0, traj.duration + h, h)
    return times, np.array([traj.sample(t) for t in times])


def test_endpoints_are_exact_and_time_is_clipped():
    start = np.array([0.1, -0.2, 0.05, 1.0, 0.3, -0.4])
    goal = np.array([-0.3, 0.4, 0.2, -2.0, -1.0, 1.2])
    traj = MoveJpTrajectory(start, goal)
    np.testing.assert_array_equal(traj.sample(0.0), start)
    np.testing.assert_array_equal(traj.sample(-3.0), start)
    np.testing.assert_array_equal(traj.sample(traj.duration), goal)
    np.testing.assert_array_equal(traj.sample(traj.duration + 5.0), goal)
    assert not traj.done(0.5 * traj.duration) and traj.done(traj.duration) and traj.done(1e9)


@pytest.mark.parametrize("seed", range(6))
def test_velocity_and_acceleration_limits_hold_and_joints_arrive_together(seed):
    rng = np.random.default_rng(seed)
    start, goal = random_poses(rng, 2, margin=0.0)
    traj = MoveJpTrajectory(start, goal)
    h = 1e-4
    times, q = sampled(traj, h)
    vel = np.diff(q, axis=0) / h
    acc = np.diff(q, n=2, axis=0) / h ** 2
    assert np.all(np.abs(vel) <= psm_model.MOVE_JP_MAX_VEL * (1 + 1e-6))
    assert np.all(np.abs(acc) <= psm_model.MOVE_JP_MAX_ACC * (1 + 1e-4))
    # Monotonic per joint: no overshoot.
    assert np.all(np.diff(q, axis=0) * np.sign(goal - start) >= -1e-12)
    # Synchronised: every joint still moving shortly before the end, all at the goal at the end.
    before_end = traj.sample(traj.duration - 1e-3)
    assert np.all(np.abs(before_end - goal) > 0)
    np.testing.assert_allclose(q[-1], goal, atol=1e-9)


def minimum_duration(distance, vmax, amax):
    if distance >= vmax ** 2 / amax:
        return distance / vmax + vmax / amax
    return 2 * math.sqrt(distance / amax)


def test_duration_is_the_slowest_joints_minimum_time():
    # Homing: insertion 0 -> 0.12 m is triangular (0.2 m/s is not reached): 2 sqrt(0.12/0.2) s,
    # close to the ~1.6 s the dVRK's simulated console took.
    home = MoveJpTrajectory(np.zeros(6), HOME)
    assert home.duration == pytest.approx(2 * math.sqrt(0.12 / 0.2))
    # Trapezoidal yaw move of 3 rad, with other joints moving less: yaw sets the duration and
    # reaches its velocity limit.
    start = np.array([-1.5, 0.0, 0.1, 0.0, 0.0, 0.0])
    goal = np.array([1.5, 0.2, 0.12, 1.0, 0.2, -0.2])
    traj = MoveJpTrajectory(start, goal)
    expected = max(minimum_duration(abs(g - s), v, a) for s, g, v, a in
                   zip(start, goal, psm_model.MOVE_JP_MAX_VEL, psm_model.MOVE_JP_MAX_ACC))
    assert traj.duration == pytest.approx(expected)
    assert traj.duration == pytest.approx(3.0 / math.radians(90) + 1.0)
    times, q = sampled(traj, 1e-3)
    peak = np.max(np.abs(np.diff(q[:, 0]))) / 1e-3
    assert peak == pytest.approx(math.radians(90), rel=1e-3)


def test_goal_is_clipped_to_the_limits():
    goal = np.array([5.0, -5.0, 0.5, 10.0, -3.0, 3.0])
    traj = MoveJpTrajectory(HOME, goal)
    expected = np.clip(goal, psm_model.JOINT_LOWER, psm_model.JOINT_UPPER)
    np.testing.assert_array_equal(traj.goal, expected)
    np.testing.assert_array_equal(traj.sample(traj.duration), expected)


def test_zero_move_has_zero_duration():
    traj = MoveJpTrajectory(HOME, HOME.copy())
    assert traj.duration == 0.0
    assert traj.done(0.0)
    np.testing.assert_array_equal(traj.sample(0.0), HOME)
    np.testing.assert_array_equal(traj.sample(1.0), HOME)
    # A move on one joint only leaves the others exactly where they were.
    goal = HOME.copy()
    goal[4] = 0.5
    one = MoveJpTrajectory(HOME, goal)
    mid = one.sample(0.5 * one.duration)
    np.testing.assert_array_equal(np.delete(mid, 4), np.delete(HOME, 4))


def test_bad_trajectory_inputs_raise():
    with pytest.raises(ValueError):
        MoveJpTrajectory(np.zeros(5), HOME)
    with pytest.raises(ValueError):
        MoveJpTrajectory(HOME, np.full(6, np.nan))
    with pytest.raises(ValueError):
        MoveJpTrajectory(HOME, HOME, max_vel=np.zeros(6))
    with pytest.raises(ValueError):
        MoveJpTrajectory(HOME, HOME).sample(float("nan"))


@pytest.mark.parametrize("seed", range(4))
def test_move_jp_fed_to_the_servo_model_never_faults_and_reaches_the_goal(seed):
    """The mock's path: full-range trajectories sampled each tick through the servo model."""
    rng = np.random.default_rng(100 + seed)
    start, goal = random_poses(rng, 2, margin=0.0)
    traj = MoveJpTrajectory(start, goal)
    model = ServoJointModel(DEFAULT_BANDWIDTH_HZ, DEFAULT_LATENCY_S, DEFAULT_DT)
    model.reset(start[None])
    for k in range(1, int(math.ceil(traj.duration / DEFAULT_DT)) + 31):
        model.step(traj.sample(k * DEFAULT_DT)[None])
        assert not model.fault[0], "tracking fault at t=%.2f s" % (k * DEFAULT_DT)
    assert np.all(np.abs(model.position[0] - traj.goal) < psm_model.MOVE_JP_GOAL_TOLERANCE)
