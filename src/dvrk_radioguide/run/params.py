"""The localisation node's private parameters, read and checked without ROS.

``read_params(private, use_sim_time, clock_step)`` takes the node's private parameters as a
dict (``rospy.get_param("~", {})``) and returns every parameter with its default filled in,
or raises ``ParamError`` (a ``config.ConfigError``) with one message that names the parameter,
what is wrong and how to fix it: an unknown (usually mistyped) name, with the nearest known one,
a wrong type or a value out of range. The node turns it into exit code 2 before anything moves.
``PARAMS`` is the table that docs/localize_node.md documents: one ``config.Field`` per parameter,
the class every YAML config section is described with too.
"""
import collections

from ..config import NOT_GIVEN, Clock, Field, ParamError, did_you_mean
from ..robot import psm_model
from ..robot.arm_namespace import ArmNameError, check_arm_name

__all__ = ["PARAMS", "ParamError", "read_params"]

#: Default watchdog bounds on a wall clock (s). measured_js/measured_cp arrive at 100 Hz: 0.2 s
#: is 20 missed samples (this 2-core test machine showed gaps up to ~0.14 s under load), and a
#: stale stream then stops the commands within 0.2 s + one servo period, < 3 control periods.
DEFAULT_MAX_AGE_S = 0.2
DEFAULT_READING_TIMEOUT_S = 1.0
#: On a simulated clock a busy machine stretches delays: looser defaults there.
SIM_AGE_SLACK, SIM_READING_SLACK = 2.0, 4.0


def _max_age(values, clock):
    return DEFAULT_MAX_AGE_S * (SIM_AGE_SLACK if clock.use_sim_time else 1.0)


def _reading_timeout(values, clock):
    return DEFAULT_READING_TIMEOUT_S * (SIM_READING_SLACK if clock.use_sim_time else 1.0)


def _stream_margin(values, clock):
    # A simulated clock ticks in steps: a sleep ends up to one step late, so the margin covers two.
    return 0.002 + (2.0 * float(clock.step) if clock.use_sim_time else 0.0)


_JOINTS_FIX = ('_{name}:="[0, 0, 0.1, 0, 0, 0]" (rad, rad, m, rad, rad, rad) or leave it unset for '
               'config/episodes.yaml\'s start pose')

#: name -> Field. A path ("config"...) is a string, empty for the package's file; an optional
#: number or joint list is None when not given; the defaults of max_js_age, max_cp_age,
#: reading_timeout and stream_margin depend on the clock (and max_cp_age on max_js_age).
PARAMS = collections.OrderedDict([
    ("arm", Field(str, "PSM1", "arm namespace: PSM1, PSM2, PSM3")),
    ("mode", Field(str, "", "bayes, hybrid_bayes, hybrid, scan or drl (empty: bayes, the best under Poisson counting)")),
    ("rate", Field(float, 10.0, "decisions per second (Hz)", 0.1, 1000.0)),
    ("servo_rate", Field(float, 100.0, "servo_jp setpoints per second (Hz)", 1.0, 5000.0)),
    ("config", Field(str, "", "controller config (default config/controller.yaml)")),
    ("policy", Field(str, "", "policy file of a policy mode (default: the mode's policy_path)")),
    ("safety_config", Field(str, "", "safety envelope config (default config/safety.yaml)")),
    ("episodes_config", Field(str, "", "start pose and step caps (default config/episodes.yaml)")),
    ("kinematics_config", Field(str, "", "probe transform (default config/kinematics.yaml)")),
    ("instrument", Field(str, psm_model.DEFAULT_INSTRUMENT, "the instrument holding the probe, by the dVRK's tool "
                         "name (its DH values)", choices=tuple(sorted(psm_model.INSTRUMENTS)),
                         fix="_instrument:=PROGRASP_FORCEPS:420093 (the paper's), PROGRASP_FORCEPS:400093, "
                             "LARGE_NEEDLE_DRIVER:420006 or LARGE_NEEDLE_DRIVER:400006: the tool type your console "
                             "has")),
    ("urdf", Field(str, "", "PSM URDF (default: the chain of ~instrument; urdf/psm_prograsp_probe.urdf for the "
                            "ProGrasp 420093)")),
    ("probe_config", Field(str, "", "the probe's model, noise and filter (default config/probe.yaml; a file written "
                                    "by calibrate_probe.py)")),
    ("noise", Field(str, "", "the controller's belief about the probe noise: paper, poisson or none "
                             "(empty: poisson for the Bayesian modes, the probe file's kind for the paper's)", choices=("", "paper", "poisson", "none"),
                    fix="_noise:=poisson (honest for a real probe), paper or none")),
    ("activity_scale", Field(float, None, "believed activity scale", 0.0, 1e6, optional=True)),
    ("background_scale", Field(float, None, "believed background scale", 0.0, 1e6, optional=True)),
    ("auto_confirm", Field(bool, False, "answer every prompt yes (mock only)")),
    ("dry_run", Field(bool, False, "compute and publish everything, never command the arm")),
    ("record_dir", Field(str, "", "where run records go (default ~/.ros/dvrk_radioguide/runs)")),
    ("register_target", Field(bool, False, "touch registration of the target")),
    ("register_param", Field(str, "/gamma_probe_sim/target", "where the registered target is written")),
    ("start_joints", Field(list, None, "start pose (6 joint values; default config/episodes.yaml)", length=6,
                           optional=True, item="joint values", fix=_JOINTS_FIX)),
    ("max_steps", Field(int, 0, "total step limit (0: the evaluation's caps)", 0, 10000000)),
    ("retract_mm", Field(float, 20.0, "retract distance along the probe axis (mm, 0: none)", 0.0, 100.0)),
    ("connect_timeout", Field(float, 10.0, "wall-clock seconds to wait for the arm and the probe", 0.1, 600.0)),
    ("move_timeout", Field(float, 30.0, "seconds a move_jp or homing may take", 1.0, 600.0)),
    ("reading_timeout", Field(float, _reading_timeout, "ROS seconds without a probe reading before the run aborts "
                                                       "(default 1 s, 4 s on simulated time)", 0.05, 60.0)),
    ("max_js_age", Field(float, _max_age, "oldest measured_js accepted before each command (ROS s; default "
                                          "0.2 s, 0.4 s on simulated time)", 0.005, 10.0)),
    ("max_cp_age", Field(float, lambda values, clock: values["max_js_age"],
                         "oldest measured_cp accepted before each command (ROS s; default as max_js_age)",
                         0.005, 10.0)),
    ("max_rejected_js", Field(int, 3, "measured_js samples rejected in a row before the run aborts", 1, 1000)),
    ("stream_margin", Field(float, _stream_margin, "the last setpoint leaves this long before the reading (s; "
                                                   "default 2 ms + 2 clock steps on simulated time)", 0.0, 1.0)),
    ("stream_min_spacing", Field(float, 0.5, "a late decision's setpoints may be squeezed down to this fraction "
                                             "of the nominal spacing (1: never; the envelope's speeds bound it "
                                             "too)", 0.1, 1.0)),
    ("servo_settle", Field(float, 0.1, "longest wait (s) for the arm to come within the servo-jump limit of a "
                                       "decision's first setpoint, nothing sent meanwhile (0: no wait)", 0.0, 1.0)),
    ("reading_topic", Field(str, "/gamma_probe/reading", "dvrk_radioguide/ProbeReading topic")),
    ("bag", Field(bool, True, "write run.bag")),
    ("bag_joint_rate", Field(float, 100.0, "largest rate (Hz) of the measured_js samples run.bag keeps",
                             1.0, 10000.0)),
    ("print_every", Field(int, 1, "console line every k steps", 1, 1000000)),
])


def read_params(private, use_sim_time=False, clock_step=0.005):
    """Every private parameter of the node, checked; ``ParamError`` names the first problem."""
    private = {} if private is None else private
    if not isinstance(private, dict):
        raise ParamError("the node's private parameters are not a mapping: %r" % (private,))
    unknown = sorted(set(private) - set(PARAMS))
    if unknown:
        name = unknown[0]
        raise ParamError("unknown parameter ~%s%s. Fix: correct its name (known: %s) or delete it with "
                         "`rosparam delete <node name>/%s`" % (name, did_you_mean(name, PARAMS, "~"),
                                                               ", ".join(PARAMS), name))
    clock = Clock(bool(use_sim_time), clock_step)
    out = {}
    for name, field in PARAMS.items():
        out[name] = field.param(name, private.get(name, NOT_GIVEN), out, clock)
    try:
        out["arm"] = check_arm_name(out["arm"])
    except ArmNameError as exc:
        raise ParamError("parameter %s" % exc)
    if out["servo_rate"] < out["rate"]:
        raise ParamError("parameter ~servo_rate: %g Hz is below ~rate %g Hz. Fix: ~servo_rate at least ~rate "
                         "(the dVRK takes 100 Hz or more)" % (out["servo_rate"], out["rate"]))
    if not out["reading_topic"]:
        raise ParamError("parameter ~reading_topic: is empty. Fix: _reading_topic:=/gamma_probe/reading")
    return out
