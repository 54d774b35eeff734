"""The bayes and hybrid_bayes modes: the stop rule, the node-facing outputs, a seeded evaluation."""
import math

import numpy as np
import pytest
import torch

from dvrk_radioguide.sim import episodes
from dvrk_radioguide.control.controller import Observation
from dvrk_radioguide.control.bayes_mode import SECTIONS as BAYES_SECTIONS
from dvrk_radioguide.control.enveloped import EnvelopedController
from dvrk_radioguide.control.modes import MODES, SCHEMAS, controller_config, make_controller
from dvrk_radioguide.control.safety import load_safety_config
from dvrk_radioguide.sim.evaluation import (END_FAULT, END_REFUSED, EpisodeResults, anytime, run_episodes, score,
                                            step_caps_for, time_budget_for)
from dvrk_radioguide.sim.simulator import default_kinematics

torch.set_num_threads(1)

KIN = default_kinematics(torch.float64, "cpu")
SETUP = episodes.EpisodeSetup.from_config()


def config(**sections):
    cfg = controller_config()
    for name, values in sections.items():
        cfg[name] = dict(cfg[name], **values)
    return cfg


def observation(q, cps, counts=None):
    q = torch.as_tensor(q, dtype=torch.float64).reshape(-1, 6)
    tip, axis = KIN.probe_tip_axis(q)
    n = q.shape[0]
    cps = torch.as_tensor(cps, dtype=torch.float64).reshape(n)
    return Observation(q, torch.zeros_like(q), tip, axis, cps, cps.clone(), torch.zeros(n, dtype=torch.long),
                       None if counts is None else torch.as_tensor(counts, dtype=torch.float64).reshape(n), None)


def test_the_stop_rule_never_declares_from_the_prior_alone():
    """A pre-operative estimate 1 mm in front of the start tip with a 0.5 mm uncertainty: the prior
    alone puts nearly all its mass within the stop radius of the tip. With readings that carry
    nothing (none arrive), the controller must not declare, however long it holds there."""
    setting = SETUP.noise_setting("poisson")
    q0 = torch.as_tensor(SETUP.start_q).reshape(1, 6)
    tip, axis = KIN.probe_tip_axis(q0)
    point = (tip + 0.001 * axis)[0].tolist()
    cfg = config(bayes_prior={"point_base_m": point, "point_sigma_mm": 0.5, "min_depth_mm": -1000.0})
    ctl = make_controller("bayes", 1, KIN, setting.params, setting.noise, config=cfg)
    obs = observation(q0, float("nan"))
    ctl.reset(obs)
    assert float(ctl.posterior.mass_within(tip, 4.0)[0]) > 0.99
    for _ in range(60):
        dec = ctl.act(observation(obs.q, float("nan")))
        assert not bool(dec.localized[0])
        obs = observation(dec.q_setpoint, float("nan"))
    assert int(ctl.posterior.readings[0]) == 0


def test_counts_from_the_observation_are_used_and_derived_without_them():
    setting = SETUP.noise_setting("poisson")
    q0 = torch.as_tensor(SETUP.start_q).reshape(1, 6)
    given = make_controller("bayes", 1, KIN, setting.params, setting.noise)
    derived = make_controller("bayes", 1, KIN, setting.params, setting.noise)
    # the same reading either as counts + dwell or as cps = counts / dwell: the same posterior
    a = observation(q0, 30.0, counts=3.0)._replace(dwell_s=torch.tensor([0.1], dtype=torch.float64))
    b = observation(q0, 30.0)
    given.reset(a)
    derived.reset(b)
    assert float(given.posterior.total_counts[0]) == 3.0 == float(derived.posterior.total_counts[0])
    assert torch.equal(given.posterior.lw, derived.posterior.lw)
    # an observation's own dwell is the one used
    c = make_controller("bayes", 1, KIN, setting.params, setting.noise)
    c.reset(observation(q0, 30.0, counts=6.0)._replace(dwell_s=torch.tensor([0.2], dtype=torch.float64)))
    assert float(c.posterior.h_stats[0, 0, 1]) == pytest.approx(0.2)


def test_what_the_node_reads():
    setting = SETUP.noise_setting("poisson")
    q0 = torch.as_tensor(SETUP.start_q).reshape(1, 6)
    ctl = make_controller("bayes", 1, KIN, setting.params, setting.noise)
    ctl.reset(observation(q0, 0.0))
    summary = ctl.summary(0, points=50)
    assert len(summary["mean_m"]) == 3 and np.asarray(summary["cov_mm2"]).shape == (3, 3)
    assert np.asarray(summary["points_m"]).shape == (50, 3) and len(summary["weights"]) == 50
    assert summary["radius95_mm"] > 10.0  # the prior: tens of mm
    lo, hi = summary["activity_range"]
    assert cfgval("activity_min") <= lo < summary["activity"] < hi <= cfgval("activity_max")
    est = ctl.estimate
    assert tuple(est.source.shape) == (1, 3) and bool(ctl.has_estimate[0])
    assert float(est.sigma_mm[0]) == pytest.approx(math.sqrt(np.trace(np.asarray(summary["cov_mm2"]))), rel=1e-9)


def cfgval(key):
    return controller_config()["bayes_prior"][key]


def test_a_seeded_evaluation_finds_strong_sources():
    """Poisson counting at activity 20 (the source 20 times the calibration source), sources within
    10 mm (sd) of the nominal target 45 mm from the start tip: there a 0.1 s reading holds about one
    count from the source against 0.03 from the background, so within the 30 s budget the readings
    carry hundreds of nats about the source, and a searcher that uses them must reach every source
    (the arm can: all targets are reachable by construction). Floor: 7 of 8 within 5 mm in 30 s,
    none declared in the wrong place (one miss allowed for a source the 30 s do not reach)."""
    setting = SETUP.noise_setting("poisson", activity_scale=20.0)
    res = run_episodes("bayes", 10.0, 8, seed=0, noise_setting=setting, setup=SETUP, batch_size=8, time_budget_s=30.0)
    row = score(res, "bayes", 10.0)
    assert row["successes"] >= 7, row
    assert row["selfstop_false"] == 0
    assert not np.any((res.end_reason == END_FAULT) | (res.end_reason == END_REFUSED))


def _angle_deg(a, b):
    return math.degrees(math.acos(max(-1.0, min(1.0, float((a * b).sum())))))


def test_a_declaration_comes_from_two_views_of_the_estimate():
    """Readings from one pose fix only the rate there, which a stronger source farther along the
    axis gives too: the stop rule confirms from a second view, turned confirm_turn_deg about the
    estimate. Paper-like noise and sources near the nominal target: every arm that declares has
    looked from two directions that far apart, been audited, and declared within 5 mm of the
    source."""
    from dvrk_radioguide.probe.cps_filter import BatchedCpsKalman
    from dvrk_radioguide.control.observation import ObservationBuilder
    from dvrk_radioguide.sim.simulator import BatchedSimulator
    setting = SETUP.noise_setting("paper")
    n = 4
    targets = torch.as_tensor(SETUP.draw_targets(10.0, n, 0), dtype=torch.float64)
    sim = BatchedSimulator(n, kinematics=KIN, probe_params=setting.params, noise=setting.noise, q_start=SETUP.start_q,
                           seed=3)
    builder = ObservationBuilder(KIN, BatchedCpsKalman.from_config(n, noise=setting.noise,
                                                                   like=torch.zeros(n, dtype=torch.float64)))
    ctl = make_controller("bayes", n, KIN, setting.params, setting.noise, config=config(bayes_prior={"sigma_mm": 10.0}))
    turn = ctl.section["confirm_turn_deg"]
    q, cps = sim.reset(targets=targets)
    obs = builder.reset(q, cps)
    ctl.reset(obs)
    left_axes = [[] for _ in range(n)]   # the axis each time an arm left a view
    declared = torch.zeros(n, dtype=torch.bool)
    for _ in range(600):
        view_before = ctl.view.clone()
        axis_before = torch.as_tensor(obs.axis).clone()
        dec = ctl.act(obs)
        for i in range(n):
            if int(view_before[i]) != int(ctl.view[i]):
                left_axes[i].append(axis_before[i])
        newly = dec.localized & ~declared
        for i in torch.nonzero(newly).flatten().tolist():
            assert left_axes[i], "arm %d declared from one view" % i
            assert max(_angle_deg(a, axis_before[i]) for a in left_axes[i]) >= 0.6 * turn
            assert float(sim.last_info["distance_mm"][i]) <= 5.0
            # and the audit (as configured) looked before it did
            assert int(ctl.audits[i]) >= 1
        declared |= dec.localized
        if bool(dec.done.all()):
            break
        q, cps, _ = sim.step(dec.q_setpoint)
        obs = builder.build(q, cps)
    assert int(declared.sum()) >= 3


def test_an_arm_that_cannot_confirm_from_one_view_takes_the_other():
    """Staring from one pose narrows little but the rate there, so a posterior hovering at the
    threshold could hold the arm at one view for good. With the posterior mass near the tip held
    just below the stop probability, an arm at the estimate alternates between two views about
    confirm_turn_deg apart, each held max_stare_cycles, back to the first view's direction, and
    never declares."""
    from dvrk_radioguide.probe.cps_filter import BatchedCpsKalman
    from dvrk_radioguide.control.observation import ObservationBuilder
    from dvrk_radioguide.sim.simulator import BatchedSimulator
    setting = SETUP.noise_setting("paper")
    n = 2
    targets = torch.as_tensor(SETUP.draw_targets(10.0, n, 0), dtype=torch.float64)
    sim = BatchedSimulator(n, kinematics=KIN, probe_params=setting.params, noise=setting.noise, q_start=SETUP.start_q,
                           seed=3)
    builder = ObservationBuilder(KIN, BatchedCpsKalman.from_config(n, noise=setting.noise,
                                                                   like=torch.zeros(n, dtype=torch.float64)))
    # one Gaussian of 10 mm: with this prior the arms come to the estimate once and stay there (a
    # posterior whose 95 % radius crosses approach_radius_mm again restarts from view 0, which is
    # right but is not what this test watches)
    ctl = make_controller("bayes", n, KIN, setting.params, setting.noise,
                          config=config(bayes_prior={"sigma_mm": 10.0, "sigma_scales": [1.0]},
                                        bayes={"max_stare_cycles": 10}))
    mass_within = ctl.posterior.mass_within
    below = 0.98 * ctl.section["stop_probability"]
    ctl.posterior.mass_within = lambda *a, **k: mass_within(*a, **k).clamp_max(below)
    turn = ctl.section["confirm_turn_deg"]
    q, cps = sim.reset(targets=targets)
    obs = builder.reset(q, cps)
    ctl.reset(obs)
    switches = [[] for _ in range(n)]   # (cycle, view left, axis then)
    for k in range(400):
        view_before = ctl.view.clone()
        axis_before = torch.as_tensor(obs.axis).clone()
        dec = ctl.act(obs)
        assert not bool(dec.localized.any())
        for i in range(n):
            if int(view_before[i]) != int(ctl.view[i]):
                switches[i].append((k, int(view_before[i]), axis_before[i]))
        q, cps, _ = sim.step(dec.q_setpoint)
        obs = builder.build(q, cps)
    for i in range(n):
        # at the estimate early (sharp readings), then a switch at least every few stares
        assert len(switches[i]) >= 6, "arm %d switched views %d times" % (i, len(switches[i]))
        assert [v for _, v, _ in switches[i][:4]] == [0, 1, 0, 1]
        first, second, again = (a for _, _, a in switches[i][:3])
        assert _angle_deg(first, second) >= 0.6 * turn
        assert _angle_deg(first, again) <= 0.3 * turn


def test_a_step_with_a_joint_on_its_limit_still_closes_on_the_goal():
    """The wrist on its limits, the goal where the free solution would need more wrist: a step
    clamped after solving keeps the other joints' share of a move the wrist no longer makes and
    can carry the tip away; the step within the limits closes on the goal (here from 31 mm)."""
    setting = SETUP.noise_setting("paper")
    ctl = make_controller("bayes", 1, KIN, setting.params, setting.noise)
    q = ctl.upper.clone().reshape(1, 6)
    q[0, :4] = torch.tensor([0.132, -0.147, 0.17, 0.693], dtype=torch.float64)
    goal = torch.tensor([[0.0408, 0.0085, -0.1713]], dtype=torch.float64)
    tip, axis = KIN.probe_tip_axis(q)
    start = float((tip - goal).norm()) * 1e3
    assert start > 25.0
    goal_axis = (goal - tip) / (goal - tip).norm()
    dist = [start]
    for _ in range(30):
        q = ctl._step_towards(q, tip, axis, goal, goal_axis)
        assert bool(((q >= ctl.lower) & (q <= ctl.upper)).all())
        tip, axis = KIN.probe_tip_axis(q)
        dist.append(float((tip - goal).norm()) * 1e3)
    assert max(b - a for a, b in zip(dist, dist[1:])) < 0.5, dist
    assert dist[-1] < 0.5 * start, dist


def test_the_arm_moves_a_whole_step_per_cycle_though_it_trails_its_setpoints():
    """The simulated arm, a servo, trails its setpoints by a couple of mm: with a lead of 14 mm,
    stepping the setpoint from the last one (not from where the arm is) moves the tip nearly
    step_mm per cycle on a long move, the setpoint never more than max_lead_mm ahead of the tip,
    and the arm still stops at the goal. (The shipped lead is step_mm, the arm's own pace.)"""
    from dvrk_radioguide.sim.simulator import BatchedSimulator
    setting = SETUP.noise_setting("poisson")
    ctl = make_controller("bayes", 1, KIN, setting.params, setting.noise, config=config(bayes={"max_lead_mm": 14.0})).inner
    sim = BatchedSimulator(1, kinematics=KIN, probe_params=setting.params, noise=setting.noise, q_start=SETUP.start_q,
                           seed=1)
    q0 = torch.as_tensor(SETUP.start_q, dtype=torch.float64).reshape(1, 6)
    tip0, axis0 = KIN.probe_tip_axis(q0)
    goal = tip0 + torch.tensor([[0.06, 0.03, -0.04]], dtype=torch.float64)
    q, _ = sim.reset(targets=goal)
    tip, axis = KIN.probe_tip_axis(q)
    step, lead = ctl.section["step_mm"], ctl.section["max_lead_mm"]
    last, moved = q.clone(), []
    for _ in range(15):
        last = ctl._step_towards(q, tip, axis, goal, axis0, last)
        ahead = 1e3 * float((KIN.probe_tip_axis(last)[0] - tip).norm())
        assert ahead <= lead + 1e-6
        q, _, _ = sim.step(last)
        new_tip, axis = KIN.probe_tip_axis(q)
        moved.append(1e3 * float((new_tip - tip).norm()))
        tip = new_tip
    # stepped from the arm's own pose it moved 9.9 mm per cycle here
    assert min(moved[1:5]) >= 0.93 * step, moved
    assert 1e3 * float((tip - goal).norm()) < 0.5


def test_the_planner_leaves_a_pose_below_every_hypothesis():
    """Deep in, the posterior tight above the tip: no pose that looks up at it is one the wrist can
    take. The planner then draws the tip back, or looks down the shaft, rather than staying."""
    setting = SETUP.noise_setting("paper")
    q = torch.tensor([[0.229, 0.218, 0.17, -0.002, -0.382, -0.119]], dtype=torch.float64)
    tip, axis = KIN.probe_tip_axis(q)
    cfg = config(bayes_prior={"point_base_m": [0.035, -0.040, -0.160], "point_sigma_mm": 3.0, "min_depth_mm": -1000.0})
    ctl = make_controller("bayes", 1, KIN, setting.params, setting.noise, config=cfg)
    ctl.reset(observation(q, float("nan")))
    idx = torch.tensor([0])
    goal_tip, goal_axis, score = ctl.planner.plan(idx, tip, axis, tip, axis)
    assert float((goal_tip - tip).norm()) * 1e3 > 10.0
    assert bool(ctl.planner.reach.ok(goal_tip, goal_axis)[0])
    assert math.isfinite(float(score[0]))
    # and the arm gets there: from deep below, the tip comes up towards the hypotheses
    for _ in range(40):
        q = ctl._step_towards(q, tip, axis, goal_tip, goal_axis)
        tip, axis = KIN.probe_tip_axis(q)
    assert float(tip[0, 2]) > -0.21


def test_a_source_beside_and_above_the_tip_gets_a_look_from_above_the_face():
    """From a tip 40 mm below the start, a draw 5 mm under the start face and 78 mm to the side:
    the wrist cannot turn the probe up at it from the tip, so only the shaft line looked at it,
    steeply from above. An anchor 30 mm above the start tip adds oblique looks at it from above
    the face; a draw in front of the tip, which the lines from the tip reach, gets none."""
    setting = SETUP.noise_setting("poisson")
    cfg = config(bayes_planner={"anchor_heights_mm": [30.0], "standoffs_mm": [30.0, 15.0, 6.0]})
    ctl = make_controller("bayes", 1, KIN, setting.params, setting.noise, config=cfg)
    q0 = torch.as_tensor(SETUP.start_q).reshape(1, 6)
    ctl.reset(observation(q0, float("nan")))
    start, start_axis = KIN.probe_tip_axis(q0)
    q = q0.clone()
    q[0, 2] += 0.04
    tip, axis = KIN.probe_tip_axis(q)
    idx = torch.tensor([0])
    beside = 1e3 * start[0] + torch.tensor([60.0, 50.0, -5.0], dtype=torch.float64)
    ahead = 1e3 * tip[0] + torch.tensor([20.0, 0.0, -30.0], dtype=torch.float64)
    targets = torch.stack([torch.cat([beside, torch.zeros(1, dtype=torch.float64)]),
                           torch.cat([ahead, torch.zeros(1, dtype=torch.float64)])])[None]
    anchors = ctl._anchors(idx)
    assert torch.allclose(anchors[0, 0], start[0] - 0.03 * start_axis[0])
    planner = ctl.planner
    c_tip, c_axis = planner.candidates(tip, axis, targets, tip, axis, anchors)
    assert c_tip.shape == (1, 10 * 2 + 4, 3)  # per draw: look, 2 lines x 3 standoffs, 3 anchor points
    ok = planner.usable(idx, c_tip, c_axis, 2, 1)[0]
    at = lambda family, draw: family * 2 + draw  # noqa: E731
    # the beside draw: no line from the tip; the shaft line, and now the anchor's
    assert not any(bool(ok[at(f, 0)]) for f in (0, 1, 3, 5))
    assert all(bool(ok[at(f, 0)]) for f in (2, 4, 6))
    usable = [f for f in (7, 8, 9) if bool(ok[at(f, 0)])]
    assert usable
    for f in usable:
        i = at(f, 0)
        look = 1e-3 * beside - c_tip[0, i]
        assert float(torch.dot(c_axis[0, i], look / look.norm())) > 0.9999
        shaft_axis = c_axis[0, at(2, 0)]
        assert math.degrees(math.acos(float(torch.dot(c_axis[0, i], shaft_axis)))) > 20.0
    # the farthest standoff's tip lies above the start face
    i = at(7, 0)
    assert bool(ok[i]) and float(torch.dot(c_tip[0, i] - start[0], start_axis[0])) < 0.0
    # the draw ahead of the tip keeps its lines from the tip and gets no anchor look
    assert any(bool(ok[at(f, 1)]) for f in (1, 3, 5))
    assert not any(bool(ok[at(f, 1)]) for f in (7, 8, 9))
    # without anchors the candidates are as before
    plain = make_controller("bayes", 1, KIN, setting.params, setting.noise,
                            config=config(bayes_planner={"anchor_heights_mm": []}))
    plain.reset(observation(q0, float("nan")))
    seen = []
    build = plain.planner.candidates
    plain.planner.candidates = lambda *a: seen.append(a[5]) or build(*a)
    plain.planner.plan(idx, tip, axis, tip, axis)
    assert seen == [None]


@pytest.mark.parametrize("sigma_mm, scales, ref_mm, draws", [
    (70.0, [1.0], 35.0, 32), (50.0, [1.0], 35.0, 16), (30.0, [1.0], 35.0, 8), (70.0, [1.0], 0.0, 8),
    (200.0, [1.0], 35.0, 256),
    # the node's mixture: sd 70 x sqrt((0.43^2 + 1 + 1) / 3) = 59.7 mm per axis, so 23 draws
    (70.0, [0.428571, 1.0, 1.0], 35.0, 23)])
def test_the_planner_draws_more_targets_for_a_wider_prior(sigma_mm, scales, ref_mm, draws):
    """targets x (sd / targets_sigma_mm)^2 draws (sd: the prior's per axis), never fewer than
    targets, at most 256; each draw gives the plan its own candidates (1 + 2 per standoff),
    besides the retreats, stay and keep."""
    setting = SETUP.noise_setting("poisson")
    cfg = config(bayes_prior={"sigma_mm": sigma_mm, "sigma_scales": scales},
                 bayes_planner={"targets": 8, "targets_sigma_mm": ref_mm})
    ctl = make_controller("bayes", 1, KIN, setting.params, setting.noise, config=cfg)
    q0 = torch.as_tensor(SETUP.start_q).reshape(1, 6)
    ctl.reset(observation(q0, float("nan")))
    idx = torch.tensor([0])
    assert ctl.planner.draws(idx) == draws
    tip, axis = KIN.probe_tip_axis(q0)
    seen = []
    build = ctl.planner.candidates
    ctl.planner.candidates = lambda *a: seen.append(a[2].shape[1]) or build(*a)
    goal_tip, goal_axis, score = ctl.planner.plan(idx, tip, axis, tip, axis)
    assert seen == [draws]
    assert math.isfinite(float(score[0])) and bool(ctl.planner.reach.ok(goal_tip, goal_axis)[0])


def test_hybrid_bayes_scans_first_then_searches():
    setting = SETUP.noise_setting("paper")
    res = run_episodes("hybrid_bayes", 30.0, 4, seed=0, noise_setting=setting, setup=SETUP, batch_size=4,
                       time_budget_s=15.0)
    # Phase I: at least the paper's two rounds of 26 steps, then Phase II steps
    assert np.all(res.phase1_steps >= 52) and np.all(res.phase2_steps >= 1)
    assert not np.any(res.end_reason == END_FAULT)


# -- the registry, the envelope, the budget and the anytime figures ------------------------------------

@pytest.mark.parametrize("mode", ["bayes", "hybrid_bayes"])
def test_the_modes_are_in_the_registry_behind_the_envelope_and_plan_inside_its_box(mode):
    assert MODES[mode].mode == mode and set(BAYES_SECTIONS) <= set(SCHEMAS)
    setting = SETUP.noise_setting("poisson", activity_scale=4.0)
    # a smaller box than the shipped one: the planner must use the section the envelope enforces
    section = dict(load_safety_config(), box_side_m=0.04)
    ctl = make_controller(mode, 1, KIN, setting.params, setting.noise, safety=section)
    assert isinstance(ctl, EnvelopedController) and type(ctl.inner) is MODES[mode]
    assert ctl.inner._box_cfg["box_side_m"] == 0.04
    q0 = torch.as_tensor(SETUP.start_q).reshape(1, 6)
    rng = np.random.default_rng(0)
    obs = observation(q0, 0.0)
    ctl.reset(obs)
    for _ in range(60 if mode == "bayes" else 80):
        dec = ctl.act(obs)
        obs = observation(dec.q_setpoint, float(rng.poisson(0.3)) / 0.1)
    assert not bool(ctl.refused[0])
    # every goal the planner chose lies inside the box (less its margin), so the envelope never
    # had to stop the arm against a wall
    assert bool(ctl.envelope.in_box(obs.tip)[0])


def test_a_time_budget_ends_the_episodes_of_a_bayesian_mode():
    setting = SETUP.noise_setting("poisson")
    res = run_episodes("bayes", 50.0, 2, seed=0, noise_setting=setting, setup=SETUP, batch_size=2, time_budget_s=1.0)
    assert res.time_budget_s == 1.0 and np.all(res.steps <= 10) and np.all(res.phase1_steps == 0)
    row = score(res, "bayes", 50.0)
    assert set(row["success_by_s"]) == {"30", "60", "120", "300"}
    assert time_budget_for("bayes", None, SETUP) == pytest.approx(0.1 * SETUP.budget_steps)
    assert time_budget_for("hybrid", None, SETUP) is None  # the paper's step rule
    # How an episode is cut and scored, shared with the ROS-stack evaluation: a budgeted mode has
    # the budget alone, the paper's modes their phase caps (and a total cap only when given).
    budget = SETUP.budget_steps
    assert step_caps_for("bayes", SETUP) == (budget, budget, budget, pytest.approx(0.1 * budget))
    assert step_caps_for("hybrid_bayes", SETUP, 20.0) == (200, 200, 200, 20.0)
    assert step_caps_for("hybrid", SETUP) == (SETUP.max_phase1_steps, SETUP.max_phase2_steps, None, None)
    assert step_caps_for("scan", SETUP, 20.0) == (SETUP.max_phase1_steps, SETUP.max_phase2_steps, 200, 20.0)


def test_the_anytime_figures_count_hits_by_probe_time():
    res = EpisodeResults(targets=np.zeros((5, 3)), success=np.array([True, True, True, False, True]),
                         hit_phase1=np.zeros(5, int), hit_phase2=np.zeros(5, int), declared=np.zeros(5, bool),
                         declared_distance_mm=np.zeros(5), end_reason=np.zeros(5, int), steps=np.zeros(5, int),
                         phase1_steps=np.zeros(5, int), phase2_steps=np.zeros(5, int), min_distance_mm=np.zeros(5),
                         cycles=0, wall_s=0.0, hit_steps=np.array([300, 600, 3000, 0, 1201]), control_period_s=0.1)
    fig = anytime(res)
    # hits at 30 s, 60 s, 300 s (exactly at the limit: counts) and 120.1 s; one run never hit
    assert fig["success_by_s"] == {"30": 0.2, "60": 0.4, "120": 0.4, "300": 0.8}
    assert fig["median_time_to_success_s"] == pytest.approx(0.5 * (60.0 + 120.1))
    assert fig["t50_s"] == pytest.approx(120.1)


def _tight_prior_beside_the_start(draws=8):
    """A controller at the start pose whose prior is tight (3 mm) on a point 40 mm from the tip,
    60 deg off its axis; the tip, the axis and that point (m)."""
    setting = SETUP.noise_setting("poisson")
    q0 = torch.as_tensor(SETUP.start_q, dtype=torch.float64).reshape(1, 6)
    tip, axis = KIN.probe_tip_axis(q0)
    side = torch.cross(axis, torch.tensor([[1.0, 0.0, 0.0]], dtype=torch.float64), dim=-1)
    side = side / side.norm()
    point = tip + 0.04 * (math.cos(math.radians(60)) * axis + math.sin(math.radians(60)) * side)
    cfg = config(bayes_prior={"point_base_m": [float(v) for v in point[0]], "point_sigma_mm": 3.0,
                              "min_depth_mm": -1000.0}, bayes={"travel_look_draws": draws})
    ctl = make_controller("bayes", 1, KIN, setting.params, setting.noise, config=cfg)
    ctl.reset(observation(q0, float("nan")))
    return ctl, q0, tip, axis, point


def test_on_the_way_to_a_goal_the_probe_looks_where_a_reading_says_most():
    """The posterior all on a point 60 deg off the axis, the goal's axis straight ahead: on the way
    the axis turns a whole turn (turn_deg) towards the point, not towards the goal's axis."""
    ctl, _, tip, axis, point = _tight_prior_beside_the_start()
    look = ctl._travel_axis(torch.tensor([0]), tip, axis, axis.clone())
    to_point = (point - tip) / (point - tip).norm()
    turn = ctl.section["turn_deg"]
    assert _angle_deg(look[0], axis[0]) == pytest.approx(turn, abs=0.5)
    assert _angle_deg(look[0], to_point[0]) == pytest.approx(60.0 - turn, abs=1.0)


@pytest.mark.parametrize("draws, far", [(8, True), (8, False), (0, True)])
def test_the_goals_axis_is_taken_at_the_goal_or_with_the_look_on_the_way_off(draws, far):
    """Within travel_look_min_mm of the goal, or with travel_look_draws 0, the step turns the
    axis towards the goal's axis; farther, with the look on, towards where a reading says most."""
    ctl, q0, tip, axis, point = _tight_prior_beside_the_start(draws)
    ctl = ctl.inner  # the searcher itself (its own methods are patched below)
    idx = torch.tensor([0])
    offset = (ctl.section["travel_look_min_mm"] + (20.0 if far else -10.0)) * 1e-3
    goal_tip, goal_axis = tip + offset * axis, axis.clone()
    ctl.planner.plan = lambda *a: (goal_tip, goal_axis, torch.ones(1, dtype=torch.float64))
    asked = []
    step = ctl._step_towards
    ctl._step_towards = lambda q, t, a, gt, ga, last=None: asked.append(ga.clone()) or step(q, t, a, gt, ga, last)
    ctl._phase2(idx, q0, tip, axis)
    looked_away = _angle_deg(asked[0][0], goal_axis[0]) > 1.0
    assert looked_away == (far and draws > 0)


def test_a_look_is_worth_the_mass_it_can_tell_from_the_background():
    """Detection (bayes_planner.detection): the posterior all on a point 40 mm from the tip; a look
    straight at it sees that mass (all of it over a long enough dwell), a look away from it none,
    and a longer dwell never sees less."""
    ctl, _, tip, axis, point = _tight_prior_beside_the_start(0)
    planner, idx = ctl.planner, torch.tensor([0])
    to_point = (point - tip) / (point - tip).norm()
    tips = 1e3 * tip[:, None].expand(1, 2, 3)
    axes = torch.stack([to_point, -to_point], 1)
    short = planner.detection(idx, tips, axes, 2.0)[0]
    long = planner.detection(idx, tips, axes, 1e4)[0]
    assert 0.0 < float(short[0]) < float(long[0]) <= 1.0
    assert float(long[0]) == pytest.approx(1.0, abs=1e-3)
    assert float(short[1]) == 0.0 and float(long[1]) == 0.0


@pytest.mark.parametrize("limit_mm, r95_mm, by", [(120.0, [150.0, 50.0], ["detection", "information"]),
                                                  (0.0, [150.0, 50.0], ["information", "information"]),
                                                  (120.0, [130.0, 121.0], ["detection", "detection"])])
def test_a_wide_posterior_is_searched_by_detection_a_narrower_one_by_information(limit_mm, r95_mm, by):
    """bayes_planner.detect_radius_mm: per arm, looks are valued by detection while its 95 % radius
    is above the limit, by the information bound once below it (0: always by information)."""
    setting = SETUP.noise_setting("poisson")
    cfg = config(bayes_planner={"detect_radius_mm": limit_mm})
    ctl = make_controller("bayes", 2, KIN, setting.params, setting.noise, config=cfg)
    q0 = torch.as_tensor(SETUP.start_q, dtype=torch.float64).reshape(1, 6).repeat(2, 1)
    ctl.reset(observation(q0, [float("nan")] * 2))
    planner, idx = ctl.planner, torch.tensor([0, 1])
    planner.post.radius = lambda fraction=0.95, i=None: torch.tensor(r95_mm, dtype=torch.float64)[i]
    tip, axis = KIN.probe_tip_axis(q0)
    g = torch.Generator().manual_seed(3)
    tips = 1e3 * tip[:, None] + 30.0 * torch.randn(2, 5, 3, generator=g, dtype=torch.float64)
    axes = axis[:, None] + 0.5 * torch.randn(2, 5, 3, generator=g, dtype=torch.float64)
    axes = axes / axes.norm(dim=-1, keepdim=True)
    got = planner.look_value(idx, tips, axes, 2.0)
    for arm, kind in enumerate(by):
        want = getattr(planner, kind)(idx[arm:arm + 1], tips[arm:arm + 1], axes[arm:arm + 1], 2.0)[0]
        assert torch.allclose(got[arm], want, rtol=1e-5, atol=1e-7), (arm, kind)
    # the two values differ on these looks, so the check above tells them apart
    assert not torch.allclose(planner.detection(idx, tips, axes, 2.0), planner.information(idx, tips, axes, 2.0))



def test_the_prior_mixture_is_configured_and_an_empty_one_refused():
    """``bayes_prior.sigma_scales`` reaches the posterior; [] is refused with the key's name."""
    setting = SETUP.noise_setting("poisson")
    ctl = make_controller("bayes", 1, KIN, setting.params, setting.noise,
                          config=config(bayes_prior={"sigma_scales": [0.5, 1.0]}))
    assert ctl.posterior.scales.tolist() == [0.5, 1.0]
    with pytest.raises(ValueError, match="sigma_scales"):
        make_controller("bayes", 1, KIN, setting.params, setting.noise, config=config(bayes_prior={"sigma_scales": []}))
