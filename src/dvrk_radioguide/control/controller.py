"""The one interface every localisation mode implements.

A controller sees what the robot observes (joint state, the probe pose from forward kinematics,
the CPS raw and Kalman-filtered) and returns the next joint setpoint and whether it is done. It
works on a batch of N arms: the batched simulator runs thousands, the robot node a batch of one,
with the very same objects. Tensors are torch, float64 unless a controller says otherwise.

Build one with ``dvrk_radioguide.control.modes.make_controller(mode, n, ...)``; the observation comes from
``dvrk_radioguide.control.observation.ObservationBuilder`` on both the simulator and the robot side.

One call of ``act`` is one control cycle (0.1 s at the robot node's 10 Hz): the setpoint it
returns is streamed to the arm, and the next observation is taken when the cycle ends.
"""
from collections import namedtuple

#: What a controller is given each control cycle. Shapes: q, qd (N,6); tip, axis (N,3) in metres
#: in the PSM base frame (axis a unit vector); cps_raw, cps_filtered (N,); step (N,) long, the
#: number of cycles since the arm's episode began. counts, dwell_s (N,) or None: the reading's raw
#: counts and its dwell (s) where the probe gives them (the robot's ``ProbeReading``); only the
#: Bayesian modes read them, and derive counts from cps_raw and the believed dwell without them.
Observation = namedtuple("Observation", "q qd tip axis cps_raw cps_filtered step counts dwell_s",
                         defaults=(None, None))

#: What a controller returns. q_setpoint (N,6) joint setpoint for the next cycle; done (N,) bool,
#: the controller has finished (and holds); localized (N,) bool, it declares the source found
#: (its own stop rule, no ground truth); phase (N,) long: PHASE_SCAN, PHASE_POLICY or PHASE_DONE.
Decision = namedtuple("Decision", "q_setpoint done localized phase")

PHASE_SCAN, PHASE_POLICY, PHASE_DONE = 0, 1, 2
PHASE_NAMES = {PHASE_SCAN: "phase I (scan)", PHASE_POLICY: "phase II (policy)", PHASE_DONE: "done"}


class ControllerError(ValueError):
    """A mode, config or input the controllers cannot use."""


class Controller:
    """Base class: ``reset`` starts episodes, ``act`` makes one decision for every arm."""

    #: Name used by ``--mode`` and ``~mode``.
    mode = None

    def reset(self, obs, mask=None):
        """Start a new episode for the arms where ``mask`` (N,) is true (all when None)."""
        raise NotImplementedError

    def act(self, obs):
        """Return a ``Decision`` for every arm; arms that are done keep holding their setpoint."""
        raise NotImplementedError
