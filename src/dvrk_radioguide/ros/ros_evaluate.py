"""``scripts/ros_evaluate.py``: the evaluation through the whole ROS stack, on simulated time.

N episodes of one mode and spread: the targets are the batched evaluation's
(``EpisodeSetup.draw_targets(sigma, N, seed)``), each played by the real node against the mock
PSM and the simulated probe (``launch/sim_stack.launch`` on its own master on ``--port``), on the
lockstep clock (``ros/lockstep.py``: as fast as the nodes go, and the same results however
loaded the machine; the probe's noise of episode i seeded with seed + i), or with
``--no-lockstep`` on a ``/clock`` paced at ``--speed`` x real time; scored from the ground-truth
topic like
``evaluation.run_episodes`` scores a simulated episode, and printed with
``evaluation.format_table``. Unless ``--no-batched``, the batched evaluation of the same mode,
targets and seed is run too and printed beside, with the per-episode agreement and whether the two
differ (``agreement_lines``): the difference of the success rates with Newcombe's interval, and
the exact McNemar test on the episodes only one run found.

Scored as ``evaluation.run_episodes`` cuts an episode (``evaluation.step_caps_for``): the paper's
modes by their phase step caps, a mode judged by probe time (``bayes``, ``hybrid_bayes``) by its
budget alone (the protocol's ``budget_steps``, or ``--time-budget-s``), with success by each
probe time of the anytime table. ``--activity-scale`` is the simulated source's and the node's
belief, as ``evaluate.py --activity-scale`` sets both.
"""
import argparse
import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import rosgraph
import rospy

from ..sim import episodes
from ..sim.evaluation import (TIME_BUDGET_MODES, EpisodeResults, difference_interval, evaluate,
                              format_anytime_table, format_table, mcnemar_exact_p, score, step_caps_for)
from . import lockstep
from .stack_episodes import StackEpisodes

#: Probe time of one control step: the node's default ~rate (10 Hz) and the batched simulator's.
CONTROL_PERIOD_S = 0.1


def _build_parser():
    p = argparse.ArgumentParser(prog="ros_evaluate.py", description=__doc__.splitlines()[0])
    p.add_argument("--mode", default="scan", help="scan, drl, hybrid, bayes or hybrid_bayes")
    p.add_argument("--sigma-mm", type=float, default=50.0, help="target spread (mm), as evaluate.py")
    p.add_argument("--runs", type=int, default=24, help="episodes")
    p.add_argument("--first", type=int, default=0, help="first episode index (targets first .. first+runs-1)")
    p.add_argument("--seed", type=int, default=0, help="seed of the targets (and of the batched run)")
    p.add_argument("--noise", default="paper", choices=("paper", "poisson"))
    p.add_argument("--activity-scale", type=float, default=None,
                   help="source activity relative to the paper's calibration source: the simulated probe's "
                        "and the node's belief (default config/probe.yaml)")
    p.add_argument("--time-budget-s", type=float, default=None,
                   help="probe time per episode (s), as evaluate.py: the node's max_steps and the scoring's "
                        "cap (default: the step caps of scan, drl, hybrid; budget_steps x 0.1 s for bayes, "
                        "hybrid_bayes)")
    p.add_argument("--speed", type=float, default=2.0,
                   help="simulated seconds per wall second (--no-lockstep; with lockstep: at most that, 0: no cap)")
    p.add_argument("--no-lockstep", action="store_true",
                   help="a /clock paced on the wall clock instead of the lockstep clock (results then depend on load)")
    p.add_argument("--port", type=int, default=11611, help="port of the ROS master started for this run")
    p.add_argument("--out", default=os.path.join("results", "ros_evaluation"), help="output folder")
    p.add_argument("--no-batched", action="store_true", help="skip the batched evaluation beside")
    p.add_argument("--node-param", action="append", default=[], metavar="NAME=VALUE",
                   help="a private parameter of every hybrid_localize.py run (repeatable), e.g. stream_min_spacing=1")
    p.add_argument("--timeout-s", type=float, default=900.0, help="wall-clock limit per episode")
    return p


def _node_params(items):
    """``["name=value", ...]`` as a dict (values passed to the node as given)."""
    out = {}
    for item in items:
        name, sep, value = item.partition("=")
        if not sep or not name.strip():
            raise SystemExit("--node-param wants NAME=VALUE, got %r" % item)
        out[name.strip()] = value.strip()
    return out


def _results(scores, targets, time_budget_s=None, control_period_s=CONTROL_PERIOD_S):
    """The episodes' score dicts (``StackEpisodes.run``) as ``run_episodes``' EpisodeResults."""
    def col(name, dtype):
        return np.array([s[name] for s in scores], dtype=dtype)

    return EpisodeResults(
        targets=np.asarray(targets, dtype=float), success=col("success", bool), hit_phase1=col("hit_phase1", np.int64),
        hit_phase2=col("hit_phase2", np.int64), declared=col("declared", bool),
        declared_distance_mm=col("declared_distance_mm", float), end_reason=col("end_reason", np.int64),
        steps=col("steps", np.int64), phase1_steps=col("phase1_steps", np.int64),
        phase2_steps=col("phase2_steps", np.int64), min_distance_mm=col("min_distance_mm", float),
        cycles=int(col("steps", np.int64).sum()), wall_s=float(sum(s["wall_s"] for s in scores)),
        hit_steps=col("hit_steps", np.int64), control_period_s=control_period_s, time_budget_s=time_budget_s)


def _node_run_params(args, max_steps):
    """The private parameters of every node run: ``--node-param`` first, then what the run's own
    options set (the noise; the activity and the step budget when given), which win."""
    params = dict(_node_params(args.node_param), noise=args.noise)
    if args.activity_scale is not None:
        params["activity_scale"] = "%r" % float(args.activity_scale)
    if args.time_budget_s is not None:
        params["max_steps"] = str(int(max_steps))
    return params


def _tail(results, first):
    """``results`` without its first ``first`` episodes (the per-episode arrays only)."""
    return results._replace(**{k: v[first:] for k, v in results._asdict().items() if isinstance(v, np.ndarray)})


def agreement_lines(ros_success, batched_success):
    """What the two runs' successes say about a difference between the ROS stack and the batched
    simulator: the difference of the rates with its 95 % interval (Newcombe's, which allows for
    both samples' noise), and the exact McNemar test on the episodes whose outcomes differ (the
    targets are the same; the probe noise is another stream). They agree when the interval holds 0.
    """
    ros, bat = np.asarray(ros_success, dtype=bool), np.asarray(batched_success, dtype=bool)
    n = len(ros)
    lo, hi = difference_interval(int(ros.sum()), n, int(bat.sum()), n)
    only_ros, only_bat = int((ros & ~bat).sum()), int((bat & ~ros).sum())
    agree = lo <= 0.0 <= hi
    return ["Success ROS %d of %d, batched %d of %d: difference %+.3f, 95%% interval [%+.3f, %+.3f] (Newcombe): %s"
            % (int(ros.sum()), n, int(bat.sum()), n, (ros.sum() - bat.sum()) / float(max(n, 1)), lo, hi,
               "they agree" if agree else "they DIFFER"),
            "Episodes found by one run only: %d by ROS, %d batched; exact McNemar p = %.3f"
            % (only_ros, only_bat, mcnemar_exact_p(only_ros, only_bat))]


def main(argv=None, print_fn=print):
    parser = _build_parser()
    args = parser.parse_args(argv)
    args.speed_is_default = args.speed == parser.get_default("speed")

    os.makedirs(args.out, exist_ok=True)
    setup = episodes.EpisodeSetup.from_config()
    max_p1, max_p2, max_steps, budget_s = step_caps_for(args.mode, setup, args.time_budget_s, CONTROL_PERIOD_S)
    targets = setup.draw_targets(args.sigma_mm, args.runs, args.seed, first=args.first)
    start_tip = setup.start_pose()[:3, 3]
    env = dict(os.environ, ROS_MASTER_URI="http://localhost:%d" % args.port)
    env.setdefault("ROS_HOSTNAME", "localhost")
    os.environ.update({"ROS_MASTER_URI": env["ROS_MASTER_URI"], "ROS_HOSTNAME": env["ROS_HOSTNAME"]})
    stack_log = open(os.path.join(args.out, "stack.log"), "w")
    lockstep_args = [] if args.no_lockstep else [
        "lockstep:=true", "max_speed:=%g" % (0.0 if args.speed_is_default else args.speed),
        "expect:=/mock_psm /gamma_probe_sim /ros_evaluate"]
    stack = subprocess.Popen(
        ["roslaunch", "-p", str(args.port), "dvrk_radioguide", "sim_stack.launch", "sim_time:=true",
         "speed:=%g" % args.speed, "noise:=%s" % args.noise, "seed:=%d" % args.seed,
         "target:=%s" % " ".join("%.9f" % v for v in targets[0])] + lockstep_args
        + ([] if args.activity_scale is None else ["activity_scale:=%r" % float(args.activity_scale)]),
        stdout=stack_log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, env=env)
    scores = []
    t0 = time.time()
    try:
        deadline = time.time() + 60
        while True:
            try:
                if rosgraph.Master("/ros_evaluate").is_online() and rospy.get_param("/use_sim_time", False) is True:
                    break
            except Exception:
                pass
            if time.time() > deadline or stack.poll() is not None:
                raise RuntimeError("the simulated stack did not come up (see %s)" % stack_log.name)
            time.sleep(0.5)
        rospy.init_node("ros_evaluate", disable_signals=True)
        lockstep.join(lockstep.OBSERVERS)  # sees each tick after the node, holds the clock between episodes
        runner = StackEpisodes(args.mode, os.path.join(args.out, "records"),
                               node_params=_node_run_params(args, max_steps),
                               timeout_s=args.timeout_s, seed=None if args.no_lockstep else args.seed,
                               start_tip=start_tip, radius_mm=setup.radius_mm,
                               max_phase1_steps=max_p1, max_phase2_steps=max_p2, max_steps=max_steps)
        for i, target in enumerate(targets):
            s = runner.run(target, index=args.first + i)
            scores.append(s)
            print_fn("[ros_evaluate] episode %d/%d: %s, %s, %d steps, closest %.1f mm, final %.1f mm, %.0f s wall"
                     % (i + 1, len(targets), "success at %.1f s" % (s["hit_steps"] * CONTROL_PERIOD_S)
                        if s["success"] else "miss", s["outcome"], s["steps"],
                        s["min_distance_mm"], s["final_distance_mm"], s["wall_s"]))
    finally:
        stack.send_signal(signal.SIGINT)
        try:
            stack.wait(timeout=30)
        except subprocess.TimeoutExpired:
            stack.kill()
        stack_log.close()
    res = _results(scores, targets, budget_s)
    row = score(res, args.mode, args.sigma_mm, setup.radius_mm)
    row["mode"] = "%s (ROS)" % args.mode
    rows = [row]
    agreement = None
    if not args.no_batched:
        brow, bres = evaluate(args.mode, args.sigma_mm, args.first + args.runs, args.seed, args.noise,
                              activity_scale=args.activity_scale, setup=setup, time_budget_s=args.time_budget_s)
        if args.first:
            bres = _tail(bres, args.first)
            brow = dict(brow, **score(bres, args.mode, args.sigma_mm, setup.radius_mm))
        bres_success = bres.success
        brow["mode"] = "%s (batched)" % args.mode
        rows.append(brow)
        agreement = float(np.mean(bres_success == res.success))
    table = format_table(rows) + "\n\n" + format_anytime_table(rows)
    print_fn(table)
    clock = "/clock at %g x real time" % args.speed if args.no_lockstep else "the lockstep clock"
    lines = ["Targets: EpisodeSetup.draw_targets(%g mm, %d, seed %d, first %d); noise %s, activity_scale %s; %s."
             % (args.sigma_mm, args.runs, args.seed, args.first, args.noise,
                "as config/probe.yaml" if args.activity_scale is None else "%g" % args.activity_scale, clock),
             "Scored %s." % ("by the paper's step caps (phase I %d, phase II %d)" % (max_p1, max_p2)
                             if budget_s is None else "by a probe-time budget of %g s (%d steps)%s"
                             % (budget_s, max_steps, "" if args.mode in TIME_BUDGET_MODES
                                else ", with the phase caps %d / %d" % (max_p1, max_p2))),
             "Wall time %.0f s for %d ROS episodes." % (time.time() - t0, len(scores))]
    if agreement is not None:
        lines.append("Per-episode agreement of success (ROS vs batched, same targets): %.3f" % agreement)
        lines.extend(agreement_lines(res.success, bres_success))
    for line in lines:
        print_fn(line)
    with open(os.path.join(args.out, "results.md"), "w") as f:
        f.write("# ROS-stack evaluation\n\n" + table + "\n\n" + "\n".join(lines) + "\n")
    with open(os.path.join(args.out, "episodes.json"), "w") as f:
        json.dump([{k: (None if isinstance(v, float) and not np.isfinite(v) else v) for k, v in s.items()}
                   for s in scores], f, indent=1)
    if not args.no_batched:
        with open(os.path.join(args.out, "episodes_batched.json"), "w") as f:
            json.dump([{"success": bool(bres.success[i]), "hit_steps": int(bres.hit_steps[i]),
                        "declared": bool(bres.declared[i]), "min_distance_mm": float(bres.min_distance_mm[i])}
                       for i in range(len(bres.success))], f, indent=1)
    with open(os.path.join(args.out, "results.json"), "w") as f:
        json.dump([{k: (None if isinstance(v, float) and not np.isfinite(v) else v) for k, v in r.items()}
                   for r in rows], f, indent=1)
    return rows, scores


def script_main():
    try:
        main()
    except KeyboardInterrupt:
        sys.exit(130)
