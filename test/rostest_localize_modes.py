#!/usr/bin/env python3
"""rostest node (localize_modes.test): every mode runs end to end through the ROS stack.

What only ROS shows: each mode's run on the real topics (the mock PSM, the simulated probe, the
node's servo stream, its records and markers), held to what the batched evaluation does on the
same targets. The operator flow, and decisions bit-identical to the evaluation's controller, are
pytest's (test/test_run_flow.py, test/test_run_faults.py, on the fake transport), so a few targets
per mode suffice here: ``EPISODES`` of EpisodeSetup.draw_targets(50 mm, seed 0) per mode (scan
takes 300-550 steps to a target, hybrid and drl about 100, so scan gets one). The stack runs on the
lockstep clock (``lockstep.py``: simulated time advances when every node has done its step), so
the records do not depend on the machine's load; the probe's noise of episode i is seeded with i.
For each mode the node runs once per target and is scored as the batched evaluation scores
(``run_record.score_record`` against the ground-truth topic). The batched evaluation of the same mode is run here too (64 episodes, seed 0, the same
targets and noise model) and gives what the ROS runs must do, since both run the same controller
on the same joint and probe models and differ only in the noise draws:

- no run aborts, and no declaration ("localized") is false: the stop rule declares only with the
  tip within 5 mm (no false self-stop in the batched evaluations);
- scan and hybrid reach (the tip within 5 mm at some step) every chosen target that the batched
  evaluation reaches: with the paper noise (2 % of the rate) whether a target is reached does not
  hang on the draws;
- the number of self-stops, and drl's number of reached targets (drl is the paper's weak
  baseline, whose outcome does hang on the draws), must not be below what the batched rate makes
  likely: at least the largest m with P(Binomial(n, rate) < m) <= 1 %, with the batched
  evaluation's rate over its 64 episodes and n the targets it applies to (drl: those the batched
  run reaches). With two targets a mode this floor is 1 for a self-stop rate above 90 % and 0
  below it (drl's 47 %): for drl the ROS test then shows that it runs, declares truly and
  records, not its rate, which is the batched evaluation's to measure.

The first record of each mode is checked for completeness (summary.json keys, the rosbag read
back with the rosbag API, steps.csv, report.png), and the lockstep clock must have dropped no
participant. A missing policy file of hybrid or drl fails its test.
"""
import os
import sys
import unittest

import numpy as np
import rospy
import rostest

from visualization_msgs.msg import MarkerArray

from dvrk_radioguide.run import run_record
from dvrk_radioguide.sim import episodes
from dvrk_radioguide.ros import lockstep
from dvrk_radioguide.ros.stack_episodes import StackEpisodes

from rostest_helpers import lockstep_report

PKG = "dvrk_radioguide"
#: Episodes per mode: 3 and 4 are targets every mode reaches in the batched evaluation, among the
#: shortest runs (scan about 340 steps on episode 4); episode 1 is a source 200 mm from the
#: start, at the edge of what any mode reaches.
EPISODES = {"scan": (4,), "hybrid": (3, 4), "drl": (3, 4)}
SIGMA_MM, SEED = 50.0, 0
BATCHED_RUNS = 64
#: A count below what the batched rate makes this unlikely fails the test.
UNLIKELY = 0.01
BAG_TOPICS = ("/PSM1/servo_jp", "/PSM1/move_jp", "/PSM1/measured_js", "/PSM1/operating_state",
              "/gamma_probe/reading", "/hybrid_localize/status", "/hybrid_localize/cps_raw",
              "/hybrid_localize/cps_filtered", "/hybrid_localize/estimated_source")


def binomial_floor(n, rate, unlikely=UNLIKELY):
    """The largest m with P(Binomial(n, rate) < m) <= unlikely (0 when even m = 1 is likelier)."""
    from math import comb

    below = 0.0
    for m in range(n + 1):
        if below + comb(n, m) * rate ** m * (1 - rate) ** (n - m) > unlikely:
            return m
        below += comb(n, m) * rate ** m * (1 - rate) ** (n - m)
    return n


def batched(mode, setup):
    """The batched evaluation of ``mode``: (per-episode success, per-episode declared, success rate,
    self-stop rate) over BATCHED_RUNS episodes of the same targets and noise model."""
    import torch

    from dvrk_radioguide.sim.evaluation import evaluate

    torch.set_num_threads(1)  # this test shares the machine with the whole ROS stack
    _, res = evaluate(mode, SIGMA_MM, BATCHED_RUNS, SEED, "paper", setup=setup)
    return res.success, res.declared, float(np.mean(res.success)), float(np.mean(res.declared))


def mode_unavailable(mode):
    """None when ``mode`` can run here, else why not."""
    from dvrk_radioguide import paths
    from dvrk_radioguide.control.modes import MODES, controller_config

    if mode not in MODES:
        return "mode %s is not registered in dvrk_radioguide.control.modes yet" % mode
    section = controller_config(None).get(mode, {})
    path = section.get("policy_path")
    if path:
        path = paths.resolve(path)
        if not os.path.isfile(path):
            return "the policy file %s of mode %s is not shipped yet" % (path, mode)
    return None


class TestLocalizeModes(unittest.TestCase):
    @classmethod
    def setUpClass(cls):
        rospy.init_node("rostest_localize_modes")
        lockstep.join(lockstep.OBSERVERS)
        lockstep_report()  # subscribed before any wait
        cls.setup = episodes.EpisodeSetup.from_config()
        cls.all_targets = cls.setup.draw_targets(SIGMA_MM, max(max(e) for e in EPISODES.values()) + 1, SEED)
        cls.base = rospy.get_param("/record_dir")
        cls.namespaces = set()  # marker namespaces seen (the arrays themselves are large)
        cls._sub = rospy.Subscriber("/hybrid_localize/markers", MarkerArray,
                                    lambda msg: cls.namespaces.update(m.ns for m in msg.markers), queue_size=2)

    def check_record(self, folder):
        summary = run_record.read_summary(folder)
        for key in ("mode", "outcome", "phase1_steps", "phase2_steps", "final_tip_position", "estimated_target",
                    "duration_s", "abort_reason", "config_sha256", "policy_sha256"):
            self.assertIn(key, summary)
        self.assertEqual(len(summary["config_sha256"]), 64)
        if summary["mode"] != "scan":
            self.assertEqual(len(summary["policy_sha256"]), 64)
        steps = run_record.read_steps(os.path.join(folder, "steps.csv"))
        self.assertEqual(len(steps["step"]), summary["steps"])
        with open(os.path.join(folder, "report.png"), "rb") as f:
            self.assertEqual(f.read(8), b"\x89PNG\r\n\x1a\n")
        import rosbag

        with rosbag.Bag(os.path.join(folder, "run.bag")) as bag:
            info = bag.get_type_and_topic_info().topics
            for topic in BAG_TOPICS:
                self.assertIn(topic, info, "%s missing from the bag" % topic)
            servo = [m for _, m, _ in bag.read_messages(topics=["/PSM1/servo_jp"])]
            readings = [m for _, m, _ in bag.read_messages(topics=["/gamma_probe/reading"])]
        # Ten interpolated setpoints per control step (the last decision's included).
        self.assertGreaterEqual(len(servo), 10 * summary["steps"])
        self.assertGreater(len(readings), summary["steps"])
        self.assertTrue(all(len(m.position) == 6 for m in servo))

    def run_mode(self, mode):
        why = mode_unavailable(mode)
        self.assertIsNone(why, "%s cannot run: %s" % (mode, why))
        self.assertTrue(lockstep.active(), "the bench has no lockstep clock (localize_modes.test)")
        success_b, declared_b, success_rate, declared_rate = batched(mode, self.setup)
        runner = StackEpisodes(mode, os.path.join(self.base, mode), start_tip=self.setup.start_pose()[:3, 3],
                               node_params={"noise": "paper"}, timeout_s=600, seed=SEED)
        scores = []
        episodes_of = EPISODES[mode]
        for i in episodes_of:
            s = runner.run(self.all_targets[i], index=i)
            rospy.loginfo("%s episode %d: %s, %d steps, closest %.2f mm, final tip %.2f mm from the source, %.0f s wall"
                          % (mode, i, s["outcome"], s["steps"], s["min_distance_mm"], s["final_distance_mm"], s["wall_s"]))
            scores.append(s)
            if i == episodes_of[0]:
                self.check_record(s["record"])
        outcomes = [s["outcome"] for s in scores]
        reached = [bool(s["success"]) for s in scores]
        declared = [bool(s["declared"]) for s in scores]
        reached_b = [bool(success_b[i]) for i in episodes_of]
        closest = [round(s["min_distance_mm"], 1) for s in scores]
        print("\n%s through ROS: reached %s, declared %s, closest %s mm, steps %s; batched on the same targets: "
              "reached %s, declared %s; batched rates over %d: success %.3f, self-stop %.3f"
              % (mode, reached, declared, closest, [s["steps"] for s in scores], reached_b,
                 [bool(declared_b[i]) for i in episodes_of], BATCHED_RUNS, success_rate, declared_rate))
        self.assertNotIn("aborted", outcomes, "%s outcomes %s" % (mode, outcomes))
        finals = [s["final_distance_mm"] for s in scores if s["declared"]]
        self.assertTrue(np.all(np.asarray(finals) <= 5.0), "%s declared at %s mm" % (mode, finals))
        if mode == "drl":
            n = sum(reached_b)
            need = binomial_floor(n, success_rate)
            got = sum(r for r, rb in zip(reached, reached_b) if rb)
            self.assertGreaterEqual(got, need, "drl reached %d of the %d targets the batched run reaches (at least %d "
                                               "at its success rate %.3f); closest %s mm"
                                    % (got, n, need, success_rate, closest))
        else:
            missed = [i for i, r, rb in zip(episodes_of, reached, reached_b) if rb and not r]
            self.assertEqual(missed, [], "%s did not reach episodes %s, which the batched evaluation reaches; "
                                         "closest %s mm" % (mode, missed, closest))
        need = binomial_floor(len(episodes_of), declared_rate)
        self.assertGreaterEqual(sum(declared), need, "%s declared %d of %d (at least %d at the batched self-stop rate "
                                                     "%.3f); outcomes %s" % (mode, sum(declared), len(episodes_of),
                                                                              need, declared_rate, outcomes))
        namespaces = set(self.namespaces)
        wanted = {"probe_axis", "detection_cone", "tip_path", "estimated_source"}
        if mode != "drl":
            wanted.add("phase1_heat_map")
        self.assertTrue(wanted <= namespaces, "markers seen: %s" % sorted(namespaces))
        report = lockstep_report()
        self.assertIsNotNone(report, "no report of the lockstep clock")
        self.assertEqual(report["dropped"], [], "the lockstep clock dropped a participant")

    def test_scan(self):
        self.run_mode("scan")

    def test_hybrid(self):
        self.run_mode("hybrid")

    def test_drl(self):
        self.run_mode("drl")


if __name__ == "__main__":
    rostest.rosrun(PKG, "localize_modes", TestLocalizeModes, sys.argv)
