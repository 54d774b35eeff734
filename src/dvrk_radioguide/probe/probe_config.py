"""config/probe.yaml: its sections' schemas and the loader.

The probe model (``probe_model``), the counting noise (``counting_noise``) and the CPS Kalman
filter (``cps_filter``) each read one section of the file; the schemas live here, below all three,
so that loading the file needs none of them.
"""
import os

from .. import paths
from ..config import Field, load_config

CONFIG_NAME = "probe.yaml"

PROBE_MODEL_SCHEMA = {
    "l_mm": Field(float, 26.5, "detector interaction length l in mm (paper's fit)", low=0.01, high=1000.0),
    "c1": Field(float, 173.78, "scale C1 of the geometric term in cps (paper's fit)", low=1e-9),
    "c2": Field(float, 0.29, "background C2 in cps (paper's fit)", low=0.0),
    "r_mm": Field(float, 5.0, "effective detector radius r in mm (our choice)", low=0.01, high=100.0),
    "activity_scale": Field(float, 1.0, "multiplies the source term (activity relative to the calibration source)", low=0.0),
    "background_scale": Field(float, 1.0, "multiplies the background term", low=0.0),
}

KINDS = ("none", "paper", "poisson")

NOISE_SCHEMA = {
    "kind": Field(str, "paper", "noise model: none, paper (simulated background noise) or poisson", choices=KINDS),
    "dwell_s": Field(float, 0.1, "counting time per reading in s (poisson)", low=1e-6, high=3600.0),
    "sigma_abs": Field(float, 0.01, "absolute Gaussian noise in cps (paper)", low=0.0),
    "sigma_rel": Field(float, 0.02, "relative Gaussian noise, fraction of the rate (paper)", low=0.0, high=10.0),
}

KALMAN_SCHEMA = {
    "q": Field(float, 2.0, "process noise: variance of the rate's random walk, cps^2 per step", low=0.0),
    "r_mode": Field(str, "auto", "measurement variance R: auto (from the noise model, fixed if it is none), "
                                 "noise (from the noise model) or fixed", choices=("auto", "noise", "fixed")),
    "r_fixed": Field(float, 1.0, "R in cps^2 when it is fixed", low=1e-12),
    "rate_floor": Field(float, 1.0, "R uses max(estimate, rate_floor) cps", low=1e-6),
}

SCHEMAS = {"probe_model": PROBE_MODEL_SCHEMA, "noise": NOISE_SCHEMA, "kalman": KALMAN_SCHEMA}


def default_path():
    """The shipped config/probe.yaml."""
    return paths.config_file(CONFIG_NAME)


def load_probe_config(path=None):
    """Load and validate config/probe.yaml (or ``path``); returns section name -> values."""
    return load_config(default_path() if path is None else os.fspath(path), SCHEMAS)
