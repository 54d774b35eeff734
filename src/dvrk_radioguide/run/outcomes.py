"""How a localisation run ends: its exit codes, and the errors that end it early.

Exit codes (docs/localize_node.md): 0 localised; 1 not localised (step limit, controller done
without declaring); 2 bad parameters or set-up (nothing moved); 3 aborted by the operator (no,
Ctrl+C, Ctrl+D, shutdown); 4 aborted by the robot, a sensor or the safety envelope.
"""
import numpy as np

EXIT_LOCALIZED, EXIT_NOT_LOCALIZED, EXIT_BAD_PARAMS, EXIT_OPERATOR, EXIT_ROBOT = 0, 1, 2, 3, 4


class RunAborted(Exception):
    """The run cannot go on; ``code`` is the exit code, ``kind`` a ``run_record.ABORT_KINDS`` code,
    ``t`` the ROS time at which the abort was decided (None: when it is caught)."""

    def __init__(self, reason, code=EXIT_ROBOT, kind="internal", t=None):
        super().__init__(reason)
        self.reason = reason
        self.code = code
        self.kind = kind
        self.t = t


class StartupError(Exception):
    """Bad input at start-up: one message naming the problem and its fix; exit 2."""


class LocalizeError(ValueError):
    """An input the run's control cycle cannot use (a jump, a bad vector...)."""


def finite_vector(value, n, what):
    """``value`` as a float array (n,), or LocalizeError naming ``what``."""
    v = np.asarray(value, dtype=float).reshape(-1)
    if v.shape != (n,) or not np.all(np.isfinite(v)):
        raise LocalizeError("%s must be %d finite numbers, got %r" % (what, n, value))
    return v
