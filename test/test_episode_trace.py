"""sim/episode_trace.py and scripts/trace_episode.py: one episode of a Bayesian mode, second by
second, from the same episodes as the evaluation."""
import json

import numpy as np
import pytest

from dvrk_radioguide.sim import episodes as episodes_mod
from dvrk_radioguide.sim.episode_trace import TraceError, main, per_second, trace_episode
from dvrk_radioguide.sim.evaluation import run_episodes


@pytest.fixture(scope="module")
def setup():
    return episodes_mod.EpisodeSetup.from_config()


@pytest.fixture(scope="module")
def strong_nominal(setup):
    """Episode 1 of 2 at the nominal target (spread 0.01 mm), activity 4, Poisson counts, dwell
    0.1 s, r = 5 mm, the node's 70 mm prior, 20 s of probe time."""
    return trace_episode(0.01, 3, 1, "poisson", 4.0, runs=2, budget_s=20.0, setup=setup)


def test_the_trace_is_the_evaluations_episode(setup, strong_nominal):
    trace = strong_nominal
    evaluation = run_episodes("bayes", 0.01, 2, 3, setup.noise_setting("poisson", 4.0), setup, 2, time_budget_s=20.0)
    assert np.allclose(trace["source_mm"], 1e3 * np.asarray(evaluation.targets[1]), atol=0.05)
    assert (trace["hit_s"] is not None) == bool(evaluation.success[1])
    if trace["hit_s"] is not None:  # the same run, found at the same cycle
        assert trace["hit_s"] == pytest.approx(0.1 * evaluation.hit_steps[1])
    assert trace["declared"] == bool(evaluation.declared[1])


def test_each_second_says_where_the_probe_looked_and_what_the_posterior_holds(strong_nominal):
    rows = strong_nominal["rows"]
    assert 1 <= len(rows) <= 20 and [r["t_s"] for r in rows] == sorted(r["t_s"] for r in rows)
    for r in rows:
        assert r["distance_mm"] >= 0 and 0 <= r["angle_deg"] <= 180 and r["counts"] >= 0
        assert r["r95_mm"] > 0 and r["mean_error_mm"] >= 0 and r["activity"] > 0
        assert len(r["tip_mm"]) == 3
    # the first second: near the prior's width (the node's prior holds 95 % within some 180 mm;
    # a second's few counts narrow it), and tight at the end of a run that found the source
    assert rows[0]["r95_mm"] > 50.0
    if strong_nominal["hit_s"] is not None:
        assert rows[-1]["r95_mm"] < 0.1 * rows[0]["r95_mm"]


def test_per_second_sums_the_counts_of_each_second():
    cycles = [(np.zeros(3), 50.0 - i, 10.0, 1.0 if i % 2 else 0.0, 100.0, 20.0, 2.0) for i in range(25)]
    rows = per_second(cycles, 0.1)
    assert [r["t_s"] for r in rows] == [1.0, 2.0, 2.5]
    assert [r["counts"] for r in rows] == [5, 5, 2]
    assert rows[0]["distance_mm"] == 41.0  # as at the second's last cycle


def test_the_script_prints_the_setting_and_refuses_bad_input():
    with pytest.raises(SystemExit) as exc:
        main(["--sigma-mm", "30", "--episode", "5", "--runs", "2"])  # no such episode
    assert exc.value.code == 2
    with pytest.raises(SystemExit) as exc:
        main(["--sigma-mm", "-1", "--episode", "0"])
    assert exc.value.code == 2
    with pytest.raises(TraceError):
        trace_episode(30.0, 1, 0, mode="hybrid")  # no posterior to trace
    lines = []
    assert main(["--sigma-mm", "0.01", "--episode", "0", "--runs", "1", "--activity-scale", "4",
                 "--time-budget-s", "2", "--json"], print_fn=lines.append) == 0
    trace = json.loads(lines[0])
    assert trace["noise"] == "poisson" and trace["activity_scale"] == 4.0 and trace["dwell_s"] == 0.1
    assert trace["budget_s"] == 2.0 and len(trace["rows"]) == 2
    lines = []
    main(["--sigma-mm", "0.01", "--episode", "0", "--runs", "1", "--activity-scale", "4", "--time-budget-s", "2"],
         print_fn=lines.append)
    assert lines[0].startswith("bayes, noise poisson, activity x4, dwell 0.1 s, spread 0.01 mm")
