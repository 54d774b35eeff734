"""A run's set-up from its checked parameters (no ROS): what is built before anything moves.

``RunSetup(params)`` (``params`` from ``params.read_params``) checks the files and builds the
objects of one run: the mode (the default: hybrid when its policy is shipped), the start pose and
step caps of config/episodes.yaml (``control.protocol.RunProtocol``, as the evaluation), the
controller's belief about the probe (the evaluation's noise settings by name), the controller
itself (``control.modes.make_controller(mode, 1, ...)``: the very object the batched evaluation
measures), the kinematics (KDL from the URDF, batched torch for the controller), the observation
builder with its Kalman filter, and the numpy safety envelope that is the run's last gate.

Bad input raises ``StartupError`` with one message naming the problem and its fix (or a
``ValueError`` of the config, policy or controller code, which names the file and key):
``startup_message`` turns either into the one line the node prints before it exits 2.
"""
import os

import numpy as np
import torch

from .. import config as cfg_mod
from .. import paths
from ..control import protocol
from ..control.modes import BUDGETED_MODES, MODES, controller_config, make_controller
from ..control.observation import ObservationBuilder
from ..control.safety import SafetyEnvelope, load_safety_config
from ..probe.counting_noise import NoiseModel
from ..probe.cps_filter import BatchedCpsKalman
from ..probe.probe_model import ProbeParams
from ..robot import kinematics as kin_mod
from ..robot import dh_kinematics, psm_model
from ..robot.batched_kinematics import BatchedPsmKinematics
from ..robot.kinematics import PsmKinematics
from ..robot.kinematics_check import compare_with_console
from .markers import cone_half_angle
from .outcomes import StartupError
from .servo_stream import ticks_per_decision

#: Joint vectors at which a given URDF is compared with ~instrument's DH chain.
_CHECK_Q = (psm_model.HOME_JP, np.array([0.3, -0.2, 0.15, 0.5, 0.3, -0.4]),
            np.array([-0.5, 0.4, 0.05, -1.0, -0.6, 0.7]))


#: The mode when ~mode is not given: the one that measures best under Poisson counting, the
#: statistics of a real probe (docs/results_poisson.md: bayes finds the source in 56-81 % of the
#: runs within 300 s where the paper's hybrid finds it in 0-3 %).
DEFAULT_MODE = "bayes"

#: The noise belief when ~noise is not given, for the modes whose likelihood is of the raw counts:
#: a real probe counts photons. The paper's modes keep the probe file's kind (their reproduction).
COUNTING_NOISE = "poisson"


def default_noise(mode, probe_config):
    """The controller's noise belief when ~noise is empty."""
    if mode in BUDGETED_MODES:
        return COUNTING_NOISE
    return NoiseModel.from_config(probe_config).kind


def _existing(path, what, fix):
    if not os.path.isfile(path):
        raise StartupError("%s %s does not exist. Fix: %s" % (what, path, fix))
    return path


def startup_message(message, limit=700):
    """A start-up error on one line, its middle elided when very long (a torch error inside a
    policy one), with a fix named."""
    text = " ".join(str(message).split())
    if len(text) > limit:
        text = text[:limit // 2] + " [...] " + text[-(limit // 2 - 10):]
    if "fix" not in text.lower() and "use " not in text.lower():
        text += ". Fix: correct the file, key or parameter named here (config files are strict: docs/localize_node.md)"
    return text


class RunSetup:
    """The checked set-up of one run; see the module docstring."""

    def __init__(self, params):
        torch.set_num_threads(1)  # 2 threads were 5x slower on a shared 2-core machine
        self.params = p = params
        self.arm_name = p["arm"]
        self.frame = "%s_base" % self.arm_name
        self.mode = p["mode"] or DEFAULT_MODE
        if self.mode not in MODES:
            raise StartupError("parameter ~mode: %r is not available. Fix: one of %s"
                               % (self.mode, ", ".join(sorted(MODES))))
        self.rate, self.servo_rate = p["rate"], p["servo_rate"]
        self.ticks = ticks_per_decision(self.rate, self.servo_rate)
        self.dry_run = p["dry_run"]
        self.record_base = paths.record_base(p["record_dir"])
        self.retract_m = p["retract_mm"] / 1000.0

        # Start pose and step caps (config/episodes.yaml, as the evaluation).
        ep_path = p["episodes_config"] or paths.config_file(protocol.CONFIG_NAME)
        run_protocol = protocol.RunProtocol.from_config(ep_path)
        self.start_q = np.asarray(run_protocol.start_q if p["start_joints"] is None else p["start_joints"],
                                  dtype=float).reshape(-1)
        if self.start_q.shape != (6,) or not psm_model.within_limits(self.start_q):
            raise StartupError("parameter ~start_joints: %s is outside the PSM's joint limits. Fix: 6 values within "
                               "%s .. %s" % (self.start_q.tolist(), psm_model.JOINT_LOWER.tolist(),
                                             psm_model.JOINT_UPPER.tolist()))
        self.max_phase1, self.max_phase2, total = run_protocol.step_caps(self.mode in BUDGETED_MODES)
        self.max_steps = p["max_steps"] if p["max_steps"] > 0 else total or self.max_phase1 + self.max_phase2

        # The controller's belief about the probe: the evaluation's noise settings by name, on the
        # probe's own file (~probe_config: a calibrated probe) or config/probe.yaml.
        self.probe_config = p["probe_config"] or paths.config_file("probe.yaml")
        _existing(self.probe_config, "the probe config (~probe_config)", "give the file calibrate_probe.py wrote, "
                  "or leave it empty for config/probe.yaml")
        noise_name = p["noise"] or default_noise(self.mode, self.probe_config)
        act, bg = p["activity_scale"], p["background_scale"]
        if noise_name in protocol.NOISE_NAMES:
            setting = run_protocol.noise_setting(noise_name, act, bg, None, probe_config=self.probe_config)
            self.probe_params, self.noise = setting.params, setting.noise
        else:
            self.noise = NoiseModel("none")
            self.probe_params = ProbeParams.from_config(self.probe_config)
            if act is not None or bg is not None:
                self.probe_params = self.probe_params.replace(
                    activity_scale=float(act if act is not None else self.probe_params.activity_scale),
                    background_scale=float(bg if bg is not None else self.probe_params.background_scale))

        # Controller config (+ the policy file of a policy mode).
        self.config_path = os.path.abspath(p["config"] or paths.config_file("controller.yaml"))
        _existing(self.config_path, "the controller config (~config)", "give an existing file in ~config or "
                  "leave it empty for config/controller.yaml")
        config = controller_config(self.config_path)
        self.policy_path = None
        section = config.get(self.mode, {})
        if "policy_path" in section:
            if p["policy"]:
                config[self.mode] = dict(section, policy_path=os.path.abspath(p["policy"]))
            self.policy_path = paths.resolve(config[self.mode]["policy_path"])
            _existing(self.policy_path, "the policy file of mode %s" % self.mode,
                      "give the policy in ~policy, train one (scripts/train_policy.py, docs/policy.md), or run "
                      "_mode:=scan")
        elif p["policy"]:
            raise StartupError("parameter ~policy given, but mode %r uses no policy. Fix: drop ~policy or choose "
                               "_mode:=hybrid or drl" % self.mode)
        self.config = config

        # The safety envelope: the same config for the controller's envelope and the run's last gate.
        self.safety_path = p["safety_config"] or paths.config_file("safety.yaml")
        _existing(self.safety_path, "the safety config (~safety_config)", "give an existing file or leave it "
                  "empty for config/safety.yaml")
        safety_section = load_safety_config(self.safety_path)

        # Kinematics: the URDF for KDL, the probe transform of config/kinematics.yaml for both.
        kin_path = p["kinematics_config"] or paths.config_file(kin_mod.CONFIG_NAME)
        _existing(kin_path, "the kinematics config (~kinematics_config)", "give an existing file or leave it "
                  "empty for config/kinematics.yaml")
        probe = cfg_mod.load_config(kin_path, {"probe": kin_mod.PROBE_SCHEMA})["probe"]
        self.instrument = p["instrument"]
        self.urdf_path = p["urdf"] or None  # None: the chain of the instrument's DH values
        if self.urdf_path:
            _existing(self.urdf_path, "the PSM URDF (~urdf)", "give your URDF's path in ~urdf, or leave it empty "
                      "for the chain of ~instrument")
        try:
            self.kdl = PsmKinematics(self.urdf_path, probe["xyz"], probe["rpy"], instrument=self.instrument)
        except ValueError as exc:
            raise StartupError("the PSM URDF %s cannot be used: %s. Fix: regenerate it with `rosrun dvrk_radioguide "
                               "generate_psm_urdf.py`, or give a PSM URDF in ~urdf" % (self.urdf_path, exc))
        if self.urdf_path:
            # The batched kinematics follow ~instrument's DH values: a URDF of another chain would
            # make the controller and the node's last gate disagree.
            verdict = compare_with_console([(q, dh_kinematics.fk_dh(q, self.instrument)) for q in _CHECK_Q],
                                           self.kdl.fk_jaw, "~urdf %s" % self.urdf_path)
            if not verdict.ok:
                raise StartupError("the URDF %s and ~instrument %s differ by %.1f mm at the jaw tip. Fix: the URDF "
                                   "of that instrument (`rosrun dvrk_radioguide generate_psm_urdf.py`), or the "
                                   "~instrument the URDF was made for" % (self.urdf_path, self.instrument,
                                                                          1e3 * verdict.position_error_m))
        self.kin = BatchedPsmKinematics.from_kinematics(self.kdl, dtype=torch.float64, device="cpu")
        self.kalman = BatchedCpsKalman.from_config(1, self.probe_config, noise=self.noise,
                                                   like=torch.zeros(1, dtype=torch.float64))
        self.builder = ObservationBuilder(self.kin, self.kalman, dt=1.0 / self.rate)
        self.controller = make_controller(self.mode, 1, self.kin, self.probe_params, self.noise, config=config,
                                          device="cpu", safety=safety_section, control_period_s=1.0 / self.rate)
        self.envelope = SafetyEnvelope(self.kdl, safety_section, control_period_s=1.0 / self.rate)
        reason = self.envelope.check_setpoint(None, self.start_q)
        if reason is not None:
            raise StartupError("the start pose %s breaks the safety envelope (%s). Fix: a start pose inside the "
                               "joint limits less the margins of %s" % (np.round(self.start_q, 4).tolist(), reason,
                                                                        self.safety_path))
        self.cone = cone_half_angle(self.probe_params)
