"""Shared pieces of the run tests (test_run_*.py): a run of the localisation on the fake transport."""
import os

import numpy as np
import pytest
import torch

from dvrk_radioguide.run.fake_transport import FakeTransport, ScriptedOperator
from dvrk_radioguide.run.localize_run import LocalizeRun
from dvrk_radioguide.run.params import read_params
from dvrk_radioguide.run.run_record import read_steps, read_summary
from dvrk_radioguide.run.startup import RunSetup
from dvrk_radioguide.sim.episodes import EpisodeSetup

#: The evaluation's nominal target (45 mm from the start tip, 30 deg off its axis).
TARGET = EpisodeSetup.from_config().nominal_target()
PERIOD = 0.1


@pytest.fixture(autouse=True)
def keep_torch_threads():
    """A run's set-up takes torch to one thread (the node's choice); the other tests keep theirs."""
    threads = torch.get_num_threads()
    yield
    torch.set_num_threads(threads)


class Run:
    """One run on the fake transport: ``run`` (LocalizeRun), ``fake`` (FakeTransport), ``lines``
    (the console), ``operator`` (ScriptedOperator or None); ``go()`` runs it."""

    def __init__(self, tmp_path, answers=None, console=None, target=TARGET, fake=None, **params):
        private = dict(mode="scan", record_dir=str(tmp_path), auto_confirm=answers is None and console is None)
        private.update(params)
        self.setup = RunSetup(read_params(private))
        self.fake = FakeTransport(target, guard=self.setup.envelope.check_setpoint, commands=not self.setup.dry_run,
                                  **(fake or {}))
        self.operator = None if answers is None else ScriptedOperator(answers)
        self.lines = []
        self.run = LocalizeRun(self.setup, self.fake, say=self.lines.append, input_fn=self.operator,
                               console=self.operator is not None if console is None else console)
        self.code = None

    def go(self):
        self.code = self.run.run()
        return self.code

    @property
    def summary(self):
        return read_summary(self.run.record_dir)

    @property
    def steps(self):
        return read_steps(os.path.join(self.run.record_dir, "steps.csv"))

    def commands(self, after=None, kinds=("servo_jp", "move_jp", "state_command", "hold")):
        """The commands the arm got (time, name, payload), those after ``after`` only if given."""
        return [c for c in self.fake.fake_arm.commands if c[1] in kinds and (after is None or c[0] > after + 1e-9)]

    def states(self):
        return [s["state"] for _, s in self.fake.statuses]


def record_is_complete(folder):
    """summary.json valid against the schema, steps.csv with a row per logged step (1, 2, ...; an
    abort may come before the last step is logged), report.png a PNG."""
    summary = read_summary(folder)
    steps = read_steps(os.path.join(folder, "steps.csv"))
    with open(os.path.join(folder, "report.png"), "rb") as stream:
        png = stream.read(8) == b"\x89PNG\r\n\x1a\n"
    rows = len(steps["step"])
    return png and summary["steps"] - 1 <= rows <= summary["steps"] and np.array_equal(steps["step"],
                                                                                        np.arange(1, rows + 1))


def _copy(value):
    return type(value)(*[v.clone() if torch.is_tensor(v) else v for v in value])


def spy_decisions(controller):
    """A list that gets every (observation, decision) the run's controller sees from now on,
    copied as they were: a reset adds (observation, None)."""
    seen = []
    reset, act = controller.reset, controller.act

    def spy_reset(obs, mask=None):
        seen.append((_copy(obs), None))
        return reset(obs, mask)

    def spy_act(obs):
        decision = act(obs)
        seen.append((_copy(obs), _copy(decision)))
        return decision

    controller.reset, controller.act = spy_reset, spy_act
    return seen
