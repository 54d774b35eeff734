"""Errors of a localisation run's inputs."""
import numpy as np


class LocalizeError(ValueError):
    """An input the run's control cycle cannot use (a jump, a bad vector...)."""


def finite_vector(value, n, what):
    """``value`` as a float array (n,), or LocalizeError naming ``what``."""
    v = np.asarray(value, dtype=float).reshape(-1)
    if v.shape != (n,) or not np.all(np.isfinite(v)):
        raise LocalizeError("%s must be %d finite numbers, got %r" % (what, n, value))
    return v
