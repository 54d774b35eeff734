"""scripts/bench_bayes.py: the decision-time benchmark runs and reads its repeats cycle by cycle
(no test times anything: the figures depend on the machine's load)."""
import argparse
import importlib.util
import os

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _bench():
    spec = importlib.util.spec_from_file_location("bench_bayes", os.path.join(ROOT, "scripts", "bench_bayes.py"))
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_repeats_play_the_same_cycles_and_each_cycle_s_shortest_time_counts():
    bench = _bench()
    args = argparse.Namespace(mode="bayes", noise="poisson", activity_scale=1.0, sigma_mm=30.0, runs=2, seed=0,
                              time_budget_s=1.0, threads=1, repeats=2)
    printed = []
    out = bench.run(args, print_fn=printed.append)
    # 1 s of probe time is 10 cycles per episode: no search ends that soon
    assert out["lengths"] == [10, 10] and out["cycles"] == 20 and out["repeats"] == 2
    assert 0.0 < out["median_ms"] <= out["p90_ms"] <= out["p99_ms"] <= out["max_ms"]
    assert "shortest of 2 repeats" in printed[-1]


def test_a_bad_repeat_count_exits_2(capsys):
    with pytest.raises(SystemExit) as exc:
        _bench().main(["--repeats", "0"])
    assert exc.value.code == 2 and "--repeats" in capsys.readouterr().err
