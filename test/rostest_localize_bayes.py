#!/usr/bin/env python3
"""rostest node (localize_bayes.test): the Bayesian searcher localises through the ROS stack on
Poisson counts.

The source: the episodes' nominal target (45 mm from the start tip, 30 deg off its axis) at four
times the paper's check source, the node believing Poisson counting and nothing about the
activity (its prior spans 0.1x-20x). There the batched evaluation of the same controller finds
the source in 31 of 32 seeded runs within 120 s of probe time and declares 31 truly; the other
declared 6.6 mm away, its readings favouring the wrong place (docs/results_poisson.md traces
it). The probe's noise here is seeded and the clock is the lockstep one, so the run does not
depend on the machine's load: a miss, an abort or a declaration away from the source points at
the ROS path (counts and dwell from ProbeReading, the servo stream, the step budget) first. Also
held: the counts the probe sent are the record's, the posterior reaches RViz as a point cloud,
the record is complete, and the lockstep clock dropped nobody.
"""
import os
import sys
import unittest

import numpy as np
import rospy
import rostest

from visualization_msgs.msg import MarkerArray

from dvrk_radioguide.ros import lockstep
from dvrk_radioguide.ros.stack_episodes import StackEpisodes
from dvrk_radioguide.run import run_record
from dvrk_radioguide.sim import episodes

from rostest_helpers import lockstep_report

PKG = "dvrk_radioguide"
SEED = 0


class TestLocalizeBayes(unittest.TestCase):
    def test_bayes_finds_the_source_on_poisson_counts(self):
        rospy.init_node("localize_bayes")
        lockstep.join(lockstep.OBSERVERS)
        lockstep_report()  # subscribed before any wait
        namespaces = set()
        rospy.Subscriber("/hybrid_localize/markers", MarkerArray,
                         lambda msg: namespaces.update(m.ns for m in msg.markers), queue_size=2)
        self.assertTrue(lockstep.active(), "the bench has no lockstep clock (localize_bayes.test)")
        setup = episodes.EpisodeSetup.from_config()
        budget = setup.budget_steps
        runner = StackEpisodes("bayes", rospy.get_param("/record_dir"), start_tip=setup.start_pose()[:3, 3],
                               node_params={}, timeout_s=800, seed=SEED, radius_mm=setup.radius_mm,
                               max_phase1_steps=budget, max_phase2_steps=budget, max_steps=budget)
        s = runner.run(setup.nominal_target(), index=0)
        print("\nbayes through ROS on Poisson counts: %s, %d steps, closest %.2f mm, final tip %.2f mm from the "
              "source, first within 5 mm at step %s, %.0f s wall"
              % (s["outcome"], s["steps"], s["min_distance_mm"], s["final_distance_mm"], s.get("hit_steps"),
                 s["wall_s"]))
        self.assertEqual(s["outcome"], "localized", "outcome %s (%s)" % (s["outcome"], s.get("abort_reason")))
        self.assertTrue(s["success"])
        self.assertLessEqual(s["final_distance_mm"], setup.radius_mm)
        self.assertLessEqual(s["steps"], budget)

        folder = s["record"]
        summary = run_record.read_summary(folder)
        self.assertEqual(summary["mode"], "bayes")
        self.assertEqual(summary["phase1_steps"], 0)
        steps = run_record.read_steps(os.path.join(folder, "steps.csv"))
        counts, dwell = np.asarray(steps["counts"]), np.asarray(steps["dwell_s"])
        self.assertEqual(len(counts), summary["steps"])
        self.assertTrue(np.all(counts == np.round(counts)) and np.all(counts >= 0))
        np.testing.assert_allclose(dwell, 0.1, rtol=1e-6)
        np.testing.assert_allclose(counts / dwell, steps["cps_raw"], rtol=1e-6)
        r95 = np.asarray(steps["posterior_r95_mm"])
        self.assertGreater(r95[0], 20.0)  # the prior's tens of mm ...
        self.assertLess(r95[-1], 5.0)     # ... down to a few at the declaration
        self.assertIn("posterior", namespaces, "markers seen: %s" % sorted(namespaces))
        with open(os.path.join(folder, "report.png"), "rb") as f:
            self.assertEqual(f.read(8), b"\x89PNG\r\n\x1a\n")
        report = lockstep_report()
        self.assertIsNotNone(report, "no report of the lockstep clock")
        self.assertEqual(report["dropped"], [], "the lockstep clock dropped a participant")


if __name__ == "__main__":
    rostest.rosrun(PKG, "localize_bayes", TestLocalizeBayes, sys.argv)
