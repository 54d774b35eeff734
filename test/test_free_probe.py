"""sim/free_probe.py and scripts/evaluate_free_probe.py: the Bayesian searcher moving a probe
with no arm (what the arm costs the search)."""
import json
import math

import pytest
import torch

from dvrk_radioguide.control.bayes_planner import ArmReach
from dvrk_radioguide.control.modes import controller_config
from dvrk_radioguide.sim import episodes as episodes_mod
from dvrk_radioguide.sim.free_probe import (ARM_PACE_MM, FreeProbeBayesController, FreeProbeKinematics, main,
                                            run_free_episodes, summarise)
from dvrk_radioguide.sim.simulator import default_kinematics


@pytest.fixture(scope="module")
def setup():
    return episodes_mod.EpisodeSetup.from_config()


def controller(setup, n=2, **kwargs):
    setting = setup.noise_setting("poisson", 4.0)
    return FreeProbeBayesController(n, default_kinematics(), setting.params, setting.noise, controller_config(None),
                                    **kwargs)


def test_the_free_probe_pose_is_its_tip_and_its_axis():
    tip = torch.tensor([[0.01, -0.02, -0.1], [0.0, 0.0, -0.05]], dtype=torch.float64)
    axis = torch.tensor([[0.0, 0.0, -2.0], [1.0, 0.0, 0.0]], dtype=torch.float64)
    kin = FreeProbeKinematics()
    pose = kin.probe_pose(FreeProbeKinematics.joints(tip, axis))
    rot = pose[:, :3, :3]
    assert torch.allclose(torch.matmul(rot.transpose(1, 2), rot), torch.eye(3, dtype=torch.float64).expand(2, 3, 3),
                          atol=1e-12)
    assert torch.allclose(torch.det(rot), torch.ones(2, dtype=torch.float64))
    assert torch.allclose(pose[:, :3, 3], tip)
    assert torch.allclose(pose[:, :3, 2], axis / axis.norm(dim=-1, keepdim=True))


def test_the_free_probe_moves_at_the_arms_pace_and_turns_at_most_its_turn(setup):
    ctl = controller(setup, turn_deg=30.0)
    tip = torch.tensor([[0.0, 0.0, -0.1], [0.0, 0.0, -0.1]], dtype=torch.float64)
    axis = torch.tensor([[0.0, 0.0, -1.0], [0.0, 0.0, -1.0]], dtype=torch.float64)
    # far goal and a reversed axis for arm 0; a goal 3 mm off and a 10 deg turn for arm 1
    goal_tip = tip + torch.tensor([[0.05, 0.0, 0.0], [0.0, 0.003, 0.0]], dtype=torch.float64)
    ten = math.radians(10.0)
    goal_axis = torch.tensor([[0.0, 0.0, 1.0], [math.sin(ten), 0.0, -math.cos(ten)]], dtype=torch.float64)
    q = ctl._step_towards(None, tip, axis, goal_tip, goal_axis)
    new_tip, new_axis = ctl.kin.probe_tip_axis(q)
    moved = (new_tip - tip).norm(dim=-1) * 1e3
    assert abs(float(moved[0]) - ARM_PACE_MM) < 1e-9
    assert torch.allclose(new_tip[1], goal_tip[1])
    turned = torch.rad2deg(torch.acos((new_axis * axis).sum(-1).clamp(-1.0, 1.0)))
    assert abs(float(turned[0]) - 30.0) < 1e-6
    assert torch.allclose(new_axis[1], goal_axis[1])


def test_every_pose_is_reachable_for_a_free_probe_and_not_for_the_arm(setup):
    ctl = controller(setup)
    # the tip 10 cm below the remote centre of motion, looking straight back up the shaft
    tip = torch.tensor([[0.0, 0.0, -0.1]], dtype=torch.float64)
    up = torch.tensor([[0.0, 0.0, 1.0]], dtype=torch.float64)
    assert bool(ctl.planner.reach.ok(tip, up).all())
    arm = ArmReach(default_kinematics(), controller_config(None)["bayes_planner"])
    assert not bool(arm.ok(tip, up).any())
    with pytest.raises(ValueError):
        controller(setup, step_mm=0.0)


def test_a_seeded_free_probe_finds_a_strong_source_at_the_nominal_target(setup):
    """Four runs at the nominal target (spread 0.01 mm), activity 4, Poisson counts, dwell 0.1 s,
    r = 5 mm, the node's 70 mm prior: the arm finds all of 64 such runs by 60 s (docs/results_poisson.md).
    The floor: at least 3 of 4 by 60 s, none declared away from the source."""
    setting = setup.noise_setting("poisson", 4.0)
    out = run_free_episodes(0.01, 4, 1, setting, setup, budget_steps=600)
    row = summarise(out, setup.radius_mm)
    assert row["success_by_s"]["60"]["found"] >= 3
    assert row["selfstop_false"] == 0
    assert row["selfstop_true"] >= 3
    # a declaration is made where the tip is, within the success radius
    assert all(d <= setup.radius_mm for d, hit in zip(out["declared_distance_mm"], out["declared"]) if hit)


def test_the_script_prints_its_setting_and_refuses_bad_input(tmp_path, capsys):
    with pytest.raises(SystemExit) as exc:
        main(["--sigma-mm", "-1"])
    assert exc.value.code == 2
    lines = []
    path = tmp_path / "free.json"
    assert main(["--sigma-mm", "0.01", "--runs", "1", "--activity-scale", "4", "--within-reach",
                 "--out", str(path)], print_fn=lines.append) == 0
    row = json.loads(lines[0])
    assert row["probe"] == "free" and row["within_reach"] is True and row["box"] is True
    assert row["noise"] == "poisson" and row["activity_scale"] == 4.0 and row["dwell_s"] == 0.1
    assert row["r_mm"] == 5.0 and row["step_mm"] == ARM_PACE_MM
    saved = json.loads(path.read_text())
    assert saved["row"] == row and len(saved["runs"]["hit_s"]) == 1
