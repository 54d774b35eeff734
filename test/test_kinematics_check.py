"""The start-up check of our kinematics against the console's measured_cp."""
import numpy as np
import pytest

from dvrk_radioguide.robot import dh_kinematics, psm_model
from dvrk_radioguide.robot.kinematics import PsmKinematics
from dvrk_radioguide.robot.kinematics_check import (POSITION_TOLERANCE_M, KinematicsCheckError,
                                                    compare_with_console)
from dvrk_radioguide.robot.urdf_kdl import pose_matrix

PROGRASP, LND = "PROGRASP_FORCEPS:420093", "LARGE_NEEDLE_DRIVER:400006"


def _samples(console_instrument, n=5, seed=0, base=None, noise_m=0.0):
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        q = rng.uniform(psm_model.JOINT_LOWER * 0.5, psm_model.JOINT_UPPER * 0.5)
        q[2] = rng.uniform(0.05, 0.2)
        pose = dh_kinematics.fk_dh(q, console_instrument)
        if base is not None:
            pose = base.dot(pose)
        pose = pose.copy()
        pose[:3, 3] += rng.normal(0.0, noise_m, 3)
        out.append((q, pose))
    return out


def test_the_same_instrument_passes_with_the_console_rounding():
    kin = PsmKinematics(instrument=PROGRASP)
    samples = [(q, np.round(p, 6)) for q, p in _samples(PROGRASP)]
    verdict = compare_with_console(samples, kin.fk_jaw, PROGRASP)
    assert verdict.ok and verdict.diagnosis is None
    assert verdict.position_error_m < 2e-6


@pytest.mark.parametrize("ours, console", [(PROGRASP, LND), (LND, PROGRASP), (PROGRASP, "PROGRASP_FORCEPS:400093"),
                                           ("LARGE_NEEDLE_DRIVER:420006", PROGRASP)])
def test_another_instrument_on_the_console_is_named_with_the_fix(ours, console):
    kin = PsmKinematics(instrument=ours)
    verdict = compare_with_console(_samples(console), kin.fk_jaw, ours)
    assert not verdict.ok
    assert verdict.best_instrument == console
    assert "_instrument:=%s" % console in verdict.diagnosis
    assert verdict.position_error_m > POSITION_TOLERANCE_M


def test_a_base_frame_shows_as_one_constant_transform():
    base = pose_matrix(np.array([0.1, -0.02, 0.05]), np.array([0.0, 0.0, 0.3]))
    kin = PsmKinematics()
    verdict = compare_with_console(_samples(PROGRASP, base=base), kin.fk_jaw, PROGRASP)
    assert not verdict.ok and verdict.best_instrument is None
    assert "constant transform" in verdict.diagnosis and "local/measured_cp" in verdict.diagnosis


def test_an_unexplained_difference_says_so():
    kin = PsmKinematics()
    verdict = compare_with_console(_samples(PROGRASP, noise_m=0.01), kin.fk_jaw, PROGRASP)
    assert not verdict.ok and "no known instrument" in verdict.diagnosis


def test_nothing_to_compare_is_an_error():
    with pytest.raises(KinematicsCheckError):
        compare_with_console([], PsmKinematics().fk_jaw, PROGRASP)
    with pytest.raises(KinematicsCheckError):
        compare_with_console([(np.zeros(5), np.eye(4))], PsmKinematics().fk_jaw, PROGRASP)
