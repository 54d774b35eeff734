"""Calibration fit: recovery of known parameters, malformed CSVs, the command line end to end."""
import os
import subprocess
import sys

import numpy as np
import pytest

from dvrk_radioguide.probe.counting_noise import NoiseModel
from dvrk_radioguide.probe.probe_fit import (
    CalibrationError,
    calibration_geometry,
    fit_probe_counts,
    fit_probe_model,
    make_synthetic_calibration,
    paper_protocol_positions,
    read_calibration_csv,
    write_calibration_csv,
)
from dvrk_radioguide.probe.probe_model import ProbeParams, expected_cps_dist_angle

ROOT = os.path.abspath(os.path.join(os.path.dirname(__file__), ".."))
SCRIPT = os.path.join(ROOT, "scripts", "fit_probe_model.py")
TRUE = ProbeParams()
START = TRUE.replace(l_mm=20.0, c1=120.0, c2=1.0)  # a start well away from the truth


def test_protocol_is_the_papers_40_positions():
    h, x = paper_protocol_positions()
    assert len(h) == 40
    grid = {(a, b) for a, b in zip(h, x)}
    assert len(grid) == 40
    assert {(a, b) for a in range(5, 50, 5) for b in (0, 5, 10, 15)} <= grid
    assert {(a, 0) for a in (1, 2, 3, 4)} <= grid


def test_calibration_geometry():
    d, alpha = calibration_geometry([3.0, 10.0, 0.0], [4.0, -10.0, 5.0])
    np.testing.assert_allclose(d, [5.0, np.sqrt(200.0), 5.0])
    np.testing.assert_allclose(alpha, [np.arctan(4 / 3.0), np.pi / 4, np.pi / 2])


def test_synthetic_set_is_seeded_and_averages_the_samples():
    a = make_synthetic_calibration(TRUE, np.random.default_rng(1))
    b = make_synthetic_calibration(TRUE, np.random.default_rng(1))
    np.testing.assert_array_equal(a.cps, b.cps)
    exact = make_synthetic_calibration(TRUE, np.random.default_rng(1), noise=NoiseModel("none"))
    np.testing.assert_allclose(exact.cps, expected_cps_dist_angle(*exact.geometry(), params=TRUE))
    # Poisson, 1 s readings, mean of 10: the contact-most point scatters by ~sqrt(70/10) cps
    assert np.max(np.abs(a.cps - exact.cps)) < 15.0
    one = make_synthetic_calibration(TRUE, np.random.default_rng(1), samples_per_point=1)
    assert np.std(one.cps - exact.cps) > np.std(a.cps - exact.cps)


@pytest.mark.parametrize("fit_r,r_true", [(False, 5.0), (True, 4.0)])
def test_noise_free_data_recover_the_parameters_exactly(fit_r, r_true):
    truth = TRUE.replace(r_mm=r_true)
    data = make_synthetic_calibration(truth, np.random.default_rng(0), noise=NoiseModel("none"))
    start = START.replace(r_mm=7.0) if fit_r else START.replace(r_mm=r_true)
    result = fit_probe_model(data, start, fit_r=fit_r)
    assert result.success
    for name in ("l_mm", "c1", "c2", "r_mm"):
        assert getattr(result.params, name) == pytest.approx(getattr(truth, name), rel=1e-6)
    assert result.rmse < 1e-6 and result.r2 == pytest.approx(1.0)
    assert set(result.fitted) == ({"l_mm", "c1", "c2", "r_mm"} if fit_r else {"l_mm", "c1", "c2"})


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_noisy_paper_protocol_recovers_the_parameters(seed):
    """Poisson readings of 1 s, 10 per position, r held at its true value.

    Stated tolerance: l within 30 %, C1 within 6 %, C2 within 0.3 cps (over 50 seeds the worst
    errors were 23 %, 4.6 % and 0.24 cps: l and C2 are the loosely determined ones, as only the
    off-axis points beyond atan(2r/l) carry l).
    """
    data = make_synthetic_calibration(TRUE, np.random.default_rng(seed))
    result = fit_probe_model(data, START)
    assert result.success
    assert result.params.l_mm == pytest.approx(TRUE.l_mm, rel=0.30)
    assert result.params.c1 == pytest.approx(TRUE.c1, rel=0.06)
    assert result.params.c2 == pytest.approx(TRUE.c2, abs=0.3)
    assert result.params.r_mm == TRUE.r_mm
    assert result.r2 > 0.99 and 0.1 < result.rmse < 3.0
    assert np.all(np.isfinite(list(result.stderr.values())))


def test_csv_round_trip(tmp_path):
    data = make_synthetic_calibration(TRUE, np.random.default_rng(3))
    path = str(tmp_path / "cal.csv")
    write_calibration_csv(path, data)
    back = read_calibration_csv(path)
    np.testing.assert_allclose(back.cps, data.cps, rtol=1e-5)
    np.testing.assert_array_equal(back.distance_mm, data.distance_mm)


def test_csv_with_extra_columns_in_any_order(tmp_path):
    path = tmp_path / "cal.csv"
    path.write_text("cps,note,lateral_mm,distance_mm\n12.5,a,0,10\n\n3.0,b,5,20\n")
    data = read_calibration_csv(str(path))
    assert data.cps.tolist() == [12.5, 3.0]
    assert data.distance_mm.tolist() == [10.0, 20.0] and data.lateral_mm.tolist() == [0.0, 5.0]


MALFORMED = [
    ("missing column", "distance_mm,cps\n10,5\n", 1, "lateral_mm", "missing column"),
    ("non-numeric cell", "distance_mm,lateral_mm,cps\n10,0,5\n20,0,abc\n", 3, "cps", "not a number"),
    ("empty file", "", 1, None, "empty file"),
    ("negative distance", "distance_mm,lateral_mm,cps\n10,0,5\n-3,0,8\n", 3, "distance_mm", "negative"),
    ("short row", "distance_mm,lateral_mm,cps\n10,0\n", 2, "cps", "2 fields"),
    ("not finite", "distance_mm,lateral_mm,cps\n10,nan,5\n", 2, "lateral_mm", "finite"),
    ("header only", "distance_mm,lateral_mm,cps\n", 2, None, "no data rows"),
]


@pytest.mark.parametrize("name,text,line,column,problem", MALFORMED, ids=[m[0] for m in MALFORMED])
def test_malformed_csv_names_line_and_column(tmp_path, name, text, line, column, problem):
    path = tmp_path / "bad.csv"
    path.write_text(text)
    with pytest.raises(CalibrationError) as info:
        read_calibration_csv(str(path))
    err = info.value
    assert err.line == line and err.column == column
    assert problem in str(err) and "line %d" % line in str(err)
    if column:
        assert repr(column) in str(err)


def _run_script(*args):
    env = dict(os.environ, PYTHONPATH=os.path.join(ROOT, "src"), MPLBACKEND="Agg")
    return subprocess.run([sys.executable, SCRIPT] + list(args), capture_output=True, text=True,
                          env=env, timeout=120)


def test_script_end_to_end_writes_the_png(tmp_path):
    csv_path = str(tmp_path / "cal.csv")
    png = str(tmp_path / "fit.png")
    write_calibration_csv(csv_path, make_synthetic_calibration(TRUE, np.random.default_rng(5)))
    proc = _run_script(csv_path, "--plot", png)
    assert proc.returncode == 0, proc.stderr
    for token in ("l_mm", "c1", "c2", "RMSE", "R^2", "(held)"):
        assert token in proc.stdout
    with open(png, "rb") as stream:
        assert stream.read(8) == b"\x89PNG\r\n\x1a\n"
    assert os.path.getsize(png) > 5000
    proc = _run_script(csv_path, "--fit-r")
    assert proc.returncode == 0, proc.stderr
    assert "(held)" not in proc.stdout  # r is fitted too


def test_script_reports_a_malformed_file_and_exits_2(tmp_path):
    path = tmp_path / "bad.csv"
    path.write_text("distance_mm,lateral_mm,cps\n10,0,5\n20,zero,3\n")
    proc = _run_script(str(path))
    assert proc.returncode == 2
    assert "line 3" in proc.stderr and "lateral_mm" in proc.stderr
    assert "Traceback" not in proc.stderr
    proc = _run_script(str(tmp_path / "missing.csv"))
    assert proc.returncode == 2 and "cannot read" in proc.stderr and "Traceback" not in proc.stderr


# -- maximum-likelihood fit of raw counts (the robot's calibration) ---------------------------

def _count_data(params, rng, target_counts=400, heights=None, laterals=None):
    """Counts at the paper's positions, each read long enough to expect ``target_counts``."""
    h, x = paper_protocol_positions() if heights is None else (heights, laterals)
    d, alpha = calibration_geometry(h, x)
    rate = expected_cps_dist_angle(d, alpha, params)
    dwell = np.clip(target_counts / rate, 1.0, 600.0)
    return d, alpha, rng.poisson(rate * dwell).astype(float), dwell


def test_count_fit_of_noise_free_counts_is_exact():
    truth = ProbeParams(l_mm=22.0, c1=150.0, c2=0.4, r_mm=4.0)
    h, x = paper_protocol_positions()
    d, alpha = calibration_geometry(h, x)
    dwell = np.full(len(d), 10.0)
    counts = expected_cps_dist_angle(d, alpha, truth) * dwell  # the expected counts themselves
    result = fit_probe_counts(d, alpha, counts, dwell, initial=ProbeParams(r_mm=5.0), fit_r=True)
    for name in ("l_mm", "c1", "c2", "r_mm"):
        assert getattr(result.params, name) == pytest.approx(getattr(truth, name), rel=1e-5)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_count_fit_recovers_parameters_within_its_counting_statistics(seed):
    """With ~400 counts per position each rate is known to ~5 %: the fitted parameters lie
    within four of the fit's own standard errors of the truth, and those errors are small."""
    truth = ProbeParams(l_mm=24.0, c1=190.0, c2=0.35, r_mm=5.0)
    d, alpha, counts, dwell = _count_data(truth, np.random.default_rng(seed))
    result = fit_probe_counts(d, alpha, counts, dwell, initial=ProbeParams(), fit_r=False)
    assert result.success
    for name in ("l_mm", "c1", "c2"):
        err = result.stderr[name]
        assert err < 0.1 * getattr(truth, name)
        assert abs(getattr(result.params, name) - getattr(truth, name)) < 4.0 * err, (name, result.summary())


def test_count_fit_refuses_bad_input():
    with pytest.raises(ValueError, match="dwell"):
        fit_probe_counts([5.0] * 5, [0.0] * 5, [1.0] * 5, [0.0] * 5)
    with pytest.raises(ValueError, match="more than 3 positions"):
        fit_probe_counts([5.0] * 3, [0.0] * 3, [1.0] * 3, [1.0] * 3)
