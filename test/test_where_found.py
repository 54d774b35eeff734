"""Where a cell's sources were found and missed (sim/where_found.py, scripts/where_found.py)."""
import json
import math
import os

import numpy as np
import pytest
import torch

from dvrk_radioguide.sim import episodes, evaluation, where_found as wf

torch.set_num_threads(1)

SETUP = episodes.EpisodeSetup.from_config()
CELL = {"mode": "bayes", "sigma_mm": 70.0, "noise": "poisson", "activity_scale": 1.0, "background_scale": 1.0,
        "prior_sigma_mm": 70.0, "prior_sigma_scales": [0.428571, 1.0, 1.0], "time_budget_s": 300.0,
        "dwell_s": 0.1, "r_mm": 5.0, "radius_mm": 5.0}


def _frame():
    pose = SETUP.start_pose()
    tip, axis = 1e3 * pose[:3, 3], pose[:3, 2]
    nominal = 1e3 * SETUP.nominal_target() - tip
    side = nominal - (nominal @ axis) * axis
    return tip, axis, side / np.linalg.norm(side)


def _source(depth_mm, across_mm):
    """A source (m) this deep in front of the start face and this far from the start axis, on the
    nominal target's side (across_mm > 0) or opposite it."""
    tip, axis, side = _frame()
    return 1e-3 * (tip + depth_mm * axis + across_mm * side)


def _folder(path, targets_m, hits_s, cell=None, runs=None):
    """An output folder as evaluate.py writes it: results.json with one row, and its episodes CSV
    (hits in s; None: not found)."""
    cell = dict(CELL if cell is None else cell)
    os.makedirs(str(path))
    n = len(targets_m) if runs is None else runs
    row = dict(cell, runs=n, successes=sum(h is not None for h in hits_s),
               success_by_s={"%g" % t: sum(h is not None and h <= t for h in hits_s) / float(n)
                             for t in (30.0, 60.0, 120.0, 300.0)})
    with open(os.path.join(str(path), "results.json"), "w") as stream:
        json.dump([row], stream)
    with open(os.path.join(str(path), "episodes_%s_sigma%g.csv" % (cell["mode"], cell["sigma_mm"])), "w") as stream:
        stream.write("episode,target_x,target_y,target_z,success,hit_phase1,hit_phase2,declared,"
                     "declared_distance_mm,end_reason,steps,phase1_steps,phase2_steps,min_distance_mm\n")
        for i, (x, h) in enumerate(zip(targets_m, hits_s)):
            steps = 0 if h is None else int(round(h / 0.1))
            stream.write("%d,%.6f,%.6f,%.6f,%d,0,%d,0,,done,3000,0,3000,1.0\n" % (
                i, x[0], x[1], x[2], h is not None, steps))
    return str(path)


def test_the_coordinates_are_the_source_s_depth_distance_from_the_nominal_target_and_azimuth():
    """The nominal target: off 0, azimuth 0, depth 45 cos 30 deg. A source 10 mm deep, 50 mm from
    the start axis on the other side: azimuth 180, off the distance to the nominal in that plane."""
    at_nominal = SETUP.nominal_target()
    across = _source(10.0, -50.0)
    c = wf.coordinates(SETUP, np.stack([at_nominal, across]))
    assert c["off"][0] == pytest.approx(0.0, abs=1e-6)
    assert c["azimuth"][0] == pytest.approx(0.0, abs=1e-3)
    assert c["depth"][0] == pytest.approx(45.0 * math.cos(math.radians(30.0)), abs=1e-6)
    assert c["depth"][1] == pytest.approx(10.0, abs=1e-6)
    assert c["azimuth"][1] == pytest.approx(180.0, abs=1e-3)
    far = math.hypot(45.0 * math.sin(math.radians(30.0)) + 50.0, 45.0 * math.cos(math.radians(30.0)) - 10.0)
    assert c["off"][1] == pytest.approx(far, abs=1e-6)


def test_a_cell_pooled_over_folders_is_split_by_where_its_sources_lie(tmp_path):
    """Two folders (seeds) of one cell: a shallow source across the axis found late, a deep one on
    the nominal's side found early, one far out never found. By 120 s and by 300 s each bin holds
    its runs and finds."""
    shallow_across, deep_near, far_out = _source(10.0, -50.0), _source(60.0, 20.0), _source(90.0, 150.0)
    a = _folder(tmp_path / "s1", [shallow_across, deep_near], [200.0, 30.0])
    b = _folder(tmp_path / "s2", [far_out, deep_near], [None, 100.0])
    report = wf.where_found([a, b], by_s=120.0, setup=SETUP)
    assert (report["runs"], report["found"], report["folders"]) == (4, 2, 2)
    depth = {(r["low"], r["runs"], r["found"]) for r in report["splits"]["depth"]}
    assert depth == {(0.0, 1, 0), (20.0, 0, 0), (40.0, 2, 2), (70.0, 1, 0)}
    for name, rows in report["splits"].items():
        assert sum(r["runs"] for r in rows) == 4, name
        for r in rows:
            assert (r["share"] is None) == (r["runs"] == 0)
            if r["runs"]:
                assert r["ci"][0] <= r["share"] <= r["ci"][1]
    late = wf.where_found([a, b], by_s=300.0, setup=SETUP)
    assert late["found"] == 3
    assert [r["found"] for r in late["splits"]["depth"]] == [1, 0, 2, 0]
    off = late["splits"]["off"]
    assert off[-1]["runs"] == 1 and off[-1]["found"] == 0  # the far source, never found
    assert late["splits"]["azimuth"][-1]["runs"] == 1 and late["splits"]["azimuth"][-1]["found"] == 1
    text = wf.format_report(late)
    assert "3 of 4 runs found by 300 s (2 folders)" in text and "| 100 mm and more | 1 | 0 | 0.00" in text


def test_a_real_evaluation_is_read_as_it_was_scored(tmp_path):
    """evaluate.py's own output, two seeds of one small cell: the split counts every run once,
    and the runs it counts found are the evaluation's successes."""
    dirs = []
    for seed in (1, 2):
        out = str(tmp_path / ("s%d" % seed))
        evaluation.main(["--mode", "bayes", "--sigma-mm", "30", "--runs", "2", "--seed", str(seed), "--noise", "paper",
                         "--batch-size", "2", "--threads", "1", "--time-budget-s", "3", "--no-plot", "--no-progress",
                         "--out", out], print_fn=lambda *a: None)
        dirs.append(out)
    rows = [json.load(open(os.path.join(d, "results.json")))[0] for d in dirs]
    report = wf.where_found(dirs, by_s=3.0, setup=SETUP)
    assert report["runs"] == 4
    assert report["found"] == sum(r["successes"] for r in rows)
    for rows_of in report["splits"].values():
        assert sum(r["runs"] for r in rows_of) == 4 and sum(r["found"] for r in rows_of) == report["found"]


def test_folders_of_other_cells_or_without_results_are_refused(tmp_path, capsys):
    x = [_source(30.0, 10.0)]
    a = _folder(tmp_path / "a", x, [10.0])
    other = _folder(tmp_path / "b", x, [10.0], cell=dict(CELL, activity_scale=4.0))
    with pytest.raises(wf.WhereFoundError, match="activity_scale differ"):
        wf.where_found([a, other], setup=SETUP)
    short = _folder(tmp_path / "c", x, [10.0], runs=2)
    with pytest.raises(wf.WhereFoundError, match="CSV has 1 runs, results.json 2"):
        wf.where_found([short], setup=SETUP)
    tampered = _folder(tmp_path / "d", x, [10.0])
    path = os.path.join(tampered, "results.json")
    rows = json.load(open(path))
    rows[0]["success_by_s"]["30"] = 0.0
    json.dump(rows, open(path, "w"))
    with pytest.raises(wf.WhereFoundError, match="finds 1 by 30 s, results.json 0"):
        wf.where_found([tampered], setup=SETUP)
    with pytest.raises(wf.WhereFoundError, match="past the cell's time budget"):
        wf.where_found([a], by_s=400.0, setup=SETUP)
    empty = tmp_path / "empty"
    empty.mkdir()
    for argv, message in (([str(empty)], "no results.json"), ([a, "--by-s", "0"], "--by-s"),
                          ([a, "--depth-edges", "0,20,10"], "increasing")):
        with pytest.raises(SystemExit) as exc:
            wf.main(argv)
        assert exc.value.code == 2
        assert message in capsys.readouterr().err
