"""Probe calibration by the robot (run/calibration.py) on the fake transport, without ROS.

The fake console's simulated probe has parameters that differ from config/probe.yaml's (the
believed ones); the calibration visits the positions, counts (Poisson), fits, and writes a probe
file; the fit recovers the true parameters within what the counts allow; the localisation then
runs with that file and localises.
"""
import math
import os

import numpy as np
import pytest

from dvrk_radioguide.probe.probe_config import load_probe_config
from dvrk_radioguide.probe.probe_model import ProbeParams
from dvrk_radioguide.run.calibration import (CSV_COLUMNS, CalibrationRun, measured_geometry, planned_dwell,
                                             position_pose, protocol_positions, read_calibration_params)
from dvrk_radioguide.run.fake_transport import FakeTransport, ScriptedOperator
from dvrk_radioguide.run.localize_run import LocalizeRun
from dvrk_radioguide.run.outcomes import EXIT_LOCALIZED, EXIT_OPERATOR
from dvrk_radioguide.run.params import ParamError, read_params
from dvrk_radioguide.run.run_record import read_summary
from dvrk_radioguide.run.startup import RunSetup

from run_support import TARGET, keep_torch_threads  # noqa: F401 - autouse

#: The probe on the fake console: not the believed config/probe.yaml (26.5 mm, 173.78, 0.29, 5 mm).
TRUE_PROBE = ProbeParams(l_mm=20.0, c1=130.0, c2=0.5, r_mm=5.0)


def _calibrate(tmp_path, **over):
    private = dict(record_dir=str(tmp_path / "records"), auto_confirm=True, positions="paper", target_counts=400,
                   max_dwell_s=15.0, retract_mm=0, out=str(tmp_path / "my_probe.yaml"))
    private.update(over)
    setup = RunSetup(read_calibration_params(private))
    # The source a little ahead of the home pose's tip, as a bench would have it.
    home_tip = setup.kdl.probe_tip_axis(np.array([0.0, 0.0, 0.12, 0.0, 0.0, 0.0]))[0]
    fake = FakeTransport(home_tip, guard=setup.envelope.check_setpoint, probe_params=TRUE_PROBE, noise="poisson",
                         seed=3)
    lines = []
    run = CalibrationRun(setup, fake, say=lines.append)
    return run, run.run(), lines, home_tip


@pytest.fixture(scope="module")
def calibrated(tmp_path_factory):
    tmp_path = tmp_path_factory.mktemp("calibration")
    run, code, lines, _ = _calibrate(tmp_path, source=[float(v) for v in _home_tip()])
    return tmp_path, run, code, lines


def _home_tip():
    setup = RunSetup(read_params({"mode": "scan"}))
    return setup.kdl.probe_tip_axis(np.array([0.0, 0.0, 0.12, 0.0, 0.0, 0.0]))[0]


def test_the_protocol_is_the_papers_visited_near_to_far():
    pairs = protocol_positions("paper")
    assert len(pairs) == 40 and len(set(pairs)) == 40
    heights = [h for h, _ in pairs]
    assert heights == sorted(heights)
    assert len(protocol_positions("quick")) < 15


def test_dwell_and_geometry():
    assert planned_dwell(100.0, 400, 1.0, 30.0) == 4.0
    assert planned_dwell(1.0, 400, 1.0, 30.0) == 30.0 and planned_dwell(1e4, 400, 1.0, 30.0) == 1.0
    ref = np.eye(4)
    ref[:3, 3] = [0.0, 0.0, -0.1]
    source = np.array([0.0, 0.0, -0.1])
    pose = position_pose(ref, source, 10.0, 5.0)
    d, alpha = measured_geometry(pose[:3, 3], pose[:3, 2], source)
    assert d == pytest.approx(math.hypot(10.0, 5.0)) and alpha == pytest.approx(math.atan2(5.0, 10.0))


def test_calibration_recovers_the_probe_within_its_counting_statistics(calibrated):
    """Each position is read for about 400 counts (a 5 % rate) or at most 15 s (the far ones).
    Tolerance from the counts themselves: every fitted parameter within four of the fit's own
    standard errors (Fisher information of the Poisson counts) of the true probe's, those errors
    small (l, C1, r under 12 %, C2, the 0.5 cps background seen beside a weak source, under 25 %),
    and the believed model's l and C1 rejected: the file describes this probe, not the belief."""
    tmp_path, run, code, lines = calibrated
    assert code == EXIT_LOCALIZED, lines[-5:]
    fit = run.fit
    assert "r_mm" in fit.fitted  # 40 positions determine r too
    for name, share in (("l_mm", 0.12), ("c1", 0.12), ("r_mm", 0.12), ("c2", 0.25)):
        true, got, err = getattr(TRUE_PROBE, name), getattr(fit.params, name), fit.stderr[name]
        assert err < share * true, (name, got, err)
        assert abs(got - true) < 4.0 * err, (name, got, true, err)
    believed = ProbeParams.from_config()
    for name in ("l_mm", "c1"):
        assert abs(getattr(believed, name) - getattr(fit.params, name)) > 3.0 * fit.stderr[name], name


def test_calibration_writes_the_probe_file_csv_and_report(calibrated):
    tmp_path, run, code, lines = calibrated
    out = str(tmp_path / "my_probe.yaml")
    sections = load_probe_config(out)
    assert sections["probe_model"]["l_mm"] == pytest.approx(run.fit.params.l_mm)
    assert sections["probe_model"]["activity_scale"] == 1.0
    assert sections["noise"] == load_probe_config(None)["noise"]  # the believed file's
    assert open(out).read() == open(os.path.join(run.record_dir, "probe.yaml")).read()
    with open(os.path.join(run.record_dir, "calibration.csv")) as stream:
        header = stream.readline().strip().split(",")
        rows = stream.read().strip().splitlines()
    assert tuple(header) == CSV_COLUMNS and len(rows) == len(run.rows) >= 30
    with open(os.path.join(run.record_dir, "calibration.png"), "rb") as stream:
        assert stream.read(8) == b"\x89PNG\r\n\x1a\n"
    assert read_summary(run.record_dir)["outcome"] == "localized"


def test_the_node_localises_with_the_fitted_file(calibrated, tmp_path):
    cal_path, run, code, lines = calibrated
    private = dict(mode="scan", record_dir=str(tmp_path), auto_confirm=True, retract_mm=0,
                   probe_config=str(cal_path / "my_probe.yaml"))
    setup = RunSetup(read_params(private))
    assert setup.probe_params.l_mm == pytest.approx(run.fit.params.l_mm)
    fake = FakeTransport(TARGET, guard=setup.envelope.check_setpoint, probe_params=TRUE_PROBE, noise="paper")
    localize = LocalizeRun(setup, fake, say=lambda text: None)
    assert localize.run() == EXIT_LOCALIZED
    summary = read_summary(localize.record_dir)
    assert summary["probe_config_path"] == str(cal_path / "my_probe.yaml")
    assert np.linalg.norm(np.array(summary["final_tip_position"]) - TARGET) < 5e-3


def test_touch_registration_and_a_no_holds(tmp_path):
    """Without ~source the operator touches the source; a no at the first move stops the run."""
    private = dict(record_dir=str(tmp_path), auto_confirm=False, positions="quick", retract_mm=0)
    setup = RunSetup(read_calibration_params(private))
    fake = FakeTransport(_home_tip(), guard=setup.envelope.check_setpoint)
    operator = ScriptedOperator(["y", "y", "y", "n"])
    run = CalibrationRun(setup, fake, say=lambda text: None, input_fn=operator, console=True)
    assert run.run() == EXIT_OPERATOR
    assert "Touch the check source" in operator.prompts[2] and "Calibration position 1/" in operator.prompts[3]
    assert [c[1] for c in fake.fake_arm.commands if c[1] in ("servo_jp", "move_jp")] == []


@pytest.mark.parametrize("private, words", [
    ({"target_count": 10}, "did you mean ~target_counts?"),
    ({"min_dwell_s": 5, "max_dwell_s": 2}, "~max_dwell_s"),
    ({"source": [0.0, 0.1]}, "~source"),
    ({"fit_r": "maybe"}, "~fit_r"),
])
def test_bad_calibration_parameters_are_named(private, words):
    with pytest.raises(ParamError, match=words.replace("?", r"\?")):
        read_calibration_params(private)
