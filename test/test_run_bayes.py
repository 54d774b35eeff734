"""The Bayesian mode on the robot path without ROS: the run (run/localize_run.py) on the fake
transport (a fake clock, the pure mock PSM, the simulated probe counting photons), end to end.

The probe gives Poisson counts (``ProbeReading``'s counts and dwell); the run feeds them to the
controller through the ObservationBuilder, follows the mode's own step budget, and records the
counts and the posterior's radius per step, the posterior as a point cloud among the markers and
in report.png; its decisions are the batched evaluation's controller's fed the same
observations (to the last bits MKL's rounding leaves).
"""
import numpy as np
import torch

from dvrk_radioguide.control.controller import Observation
from dvrk_radioguide.control.enveloped import EnvelopedController
from dvrk_radioguide.control.modes import MODES
from dvrk_radioguide.robot.batched_kinematics import BatchedPsmKinematics
from dvrk_radioguide.robot.kinematics import PsmKinematics
from dvrk_radioguide.run.localize_run import reading_counts, step_caps
from dvrk_radioguide.run.markers import SPHERE_LIST
from dvrk_radioguide.run.outcomes import EXIT_LOCALIZED, EXIT_NOT_LOCALIZED
from dvrk_radioguide.run.params import read_params
from dvrk_radioguide.run.run_record import read_summary
from dvrk_radioguide.run.startup import RunSetup
from dvrk_radioguide.run.transport import Reading
from dvrk_radioguide.sim import evaluation
from dvrk_radioguide.sim.episodes import EpisodeSetup

from run_support import Run, TARGET, keep_torch_threads, record_is_complete, spy_decisions  # noqa: F401 - keep_torch_threads: autouse

SETUP = EpisodeSetup.from_config()
RADIUS_M = 1e-3 * SETUP.radius_mm


def test_a_bayes_run_with_poisson_counts_localises_end_to_end(tmp_path):
    """The nominal target (45 mm from the start tip, 30 deg off its axis) at the calibration
    activity, Poisson counting at 10 Hz: the mode must declare the source found from its posterior
    alone, with the tip truly within the success radius, inside its 300 s budget, and never in
    the wrong place. (A rate is the evaluation's business: docs/results_poisson.md has it at the
    nominal target and at 30 mm spread about it; this seeded run, whose counts are fixed by its
    seed, checks the whole robot path does what those runs do. Of the seeds 3-9 here, 3 passes the
    source 3.7 mm away looking past it and never sees it; 4-9 declare, after 13, 47, 35, 99, 158
    and 70 s of probe time. The run uses 4: with the endgame 2 mm short of the estimate it found
    the source at 10 s and never declared, P(source within 3.5 mm) staying at 0.96-0.98 from both
    views (docs/results_poisson.md, the third pass).)"""
    r = Run(tmp_path, mode="bayes", noise="poisson", retract_mm=0, fake={"noise": "poisson", "seed": 4})
    assert step_caps(r.setup, r.run.controller) == (0, SETUP.budget_steps, SETUP.budget_steps)
    assert r.go() == EXIT_LOCALIZED
    s = r.summary
    assert s["mode"] == "bayes" and s["outcome"] == "localized" and s["phase1_steps"] == 0
    assert s["phase2_steps"] <= SETUP.budget_steps
    assert np.linalg.norm(np.array(s["final_tip_position"]) - TARGET) <= RADIUS_M
    assert record_is_complete(r.run.record_dir)
    steps = r.steps
    # the counts the probe sent are in the record, whole numbers over 0.1 s dwells, and they
    # agree with the raw rate; the posterior shrank from the prior's tens of mm to a few mm
    counts, dwell = steps["counts"], steps["dwell_s"]
    assert np.all(np.isfinite(counts)) and np.all(counts == np.round(counts)) and np.allclose(dwell, 0.1)
    np.testing.assert_allclose(counts / dwell, steps["cps_raw"], rtol=1e-9)
    r95 = steps["posterior_r95_mm"]
    assert r95[0] > 20.0 and r95[-1] < 5.0
    # the posterior is among the markers: a point cloud
    last = r.fake.markers[-1]
    cloud = [m for m in last if m.ns == "posterior"]
    assert len(cloud) == 1 and cloud[0].kind == SPHERE_LIST and len(cloud[0].points) > 10


def test_without_mode_or_noise_the_node_runs_bayes_on_poisson_counts():
    """A user who gives no ~mode gets the mode that measures best with a real probe, believing the
    probe counts photons; the paper's modes keep the probe file's noise (their reproduction), and
    an explicit ~noise always wins."""
    setup = RunSetup(read_params({}))
    assert setup.mode == "bayes" and setup.noise.kind == "poisson"
    assert RunSetup(read_params({"mode": "hybrid_bayes"})).noise.kind == "poisson"
    assert RunSetup(read_params({"mode": "scan"})).noise.kind == "paper"  # config/probe.yaml's kind
    assert RunSetup(read_params({"noise": "paper"})).noise.kind == "paper"


def test_a_reading_s_counts_reach_the_observation_only_where_the_probe_gives_them():
    assert reading_counts(Reading(1.0, 30.0, 3.0, 0.1)) == {"counts": [3.0], "dwell_s": [0.1]}
    assert reading_counts(Reading(1.0, 0.0, 0.0, 0.1)) == {"counts": [0.0], "dwell_s": [0.1]}
    # a rate without counts (a probe that gives none), or no dwell: the controller derives them
    assert reading_counts(Reading(1.0, 0.8, 0.0, 0.1)) == {}
    assert reading_counts(Reading(1.0, 30.0, 3.0, 0.0)) == {}


def test_the_run_decides_exactly_as_the_evaluation_s_bayes_controller(tmp_path):
    """The node's controller and the batched evaluation's, fed the same observations (counts and
    dwell included), make the same decisions: the same object at batch 1. The same phase, stop
    and declaration at every step, the same setpoints to 1e-12 rad: MKL's kernels need not round
    alike for the same inputs (where a tensor lies in memory may choose the code path), so two
    controllers' particle weights can differ in their last bits (bit-identical here with
    MKL_CBWR=COMPATIBLE; without it the setpoints differed by at most 9e-16 rad)."""
    r = Run(tmp_path, mode="bayes", noise="poisson", retract_mm=0, max_steps=80, fake={"noise": "poisson", "seed": 3})
    controller = r.run.controller
    assert isinstance(controller, EnvelopedController) and type(controller.inner) is MODES["bayes"]
    seen = spy_decisions(controller)
    assert r.go() in (EXIT_LOCALIZED, EXIT_NOT_LOCALIZED)
    assert len(seen) > 10 and all(o.counts is not None for o, _ in seen)
    kin = BatchedPsmKinematics.from_kinematics(PsmKinematics.from_config(), dtype=torch.float64, device="cpu")
    fresh = evaluation.make_mode_controller("bayes", 1, kin, SETUP.noise_setting("poisson"), "cpu")
    fresh.reset(seen[0][0])
    for obs, decision in seen[1:]:
        again = fresh.act(Observation(*obs))
        for name, a, b in zip(decision._fields, decision, again):
            a, b = torch.as_tensor(a), torch.as_tensor(b)
            if a.is_floating_point():
                assert torch.allclose(a, b, rtol=0.0, atol=1e-12), name
            else:
                assert torch.equal(a, b), name


def test_the_record_holds_the_prior_and_settings_that_ran(tmp_path):
    """The summary keeps the controller config as the run resolved it, so a reader of a record
    sees which prior and which searcher settings ran without the file (which may have changed
    since: its SHA-256 says only whether it did)."""
    path = tmp_path / "controller.yaml"
    path.write_text("bayes_prior:\n  sigma_mm: 40.0\n  sigma_scales: [0.5, 1.0]\n  activity_min: 0.25\n")
    r = Run(tmp_path, mode="bayes", noise="poisson", retract_mm=0, max_steps=5, config=str(path),
            fake={"noise": "poisson", "seed": 4})
    assert r.go() in (EXIT_LOCALIZED, EXIT_NOT_LOCALIZED)
    s = read_summary(r.run.record_dir)
    assert s["schema_version"] == 4
    prior = s["controller_config"]["bayes_prior"]
    assert prior["sigma_mm"] == 40.0 and prior["sigma_scales"] == [0.5, 1.0] and prior["activity_min"] == 0.25
    # keys the file left out are there with the defaults the run used
    assert prior["activity_max"] == r.setup.config["bayes_prior"]["activity_max"]
    assert s["controller_config"]["bayes_planner"] == r.setup.config["bayes_planner"]


def test_the_operator_is_told_when_the_stop_s_audit_keeps_the_arm_from_declaring(tmp_path):
    """A veto (the audit's draws put the source elsewhere) is a turn in the run the operator
    should see: one line at the step it happens, none while there is none."""
    r = Run(tmp_path, mode="bayes", noise="poisson", retract_mm=0, max_steps=6, fake={"noise": "poisson", "seed": 4})
    ctl = r.run.controller
    act, calls = ctl.act, []

    def act_vetoed_once(obs):
        decision = act(obs)
        calls.append(1)
        if len(calls) == 3:
            ctl.inner.vetoes[0] += 1
        return decision

    ctl.act = act_vetoed_once
    assert r.go() in (EXIT_LOCALIZED, EXIT_NOT_LOCALIZED)
    said = [line for line in r.lines if "the audit of the posterior" in line]
    assert len(said) == 1 and said[0].startswith("[localize] step 3:"), said
