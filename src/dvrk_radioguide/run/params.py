"""The localisation node's private parameters, read and checked without ROS.

``read_params(private, use_sim_time, clock_step)`` takes the node's private parameters as a
dict (``rospy.get_param("~", {})``) and returns every parameter with its default filled in,
or raises ``ParamError`` (a ``config.ConfigError``) with one message that names the parameter,
what is wrong and how to fix it: an unknown (usually mistyped) name, a wrong type or a value out
of range. The node turns it into exit code 2 before anything moves. ``PARAMS`` is the table that
docs/localize_node.md documents.
"""
import collections
import difflib
import math

from ..config import ConfigError
from ..robot.arm_namespace import ArmNameError, check_arm_name


class ParamError(ConfigError):
    """A private parameter that cannot be used; the message names it and the fix."""


#: name -> (kind, default, meaning, low, high). Kinds: str, path ("" = the default file), float,
#: opt_float (None/"" = not given), int, bool, joints (6 numbers, or "" = the config's).
#: A default of None for max_js_age, max_cp_age, reading_timeout and stream_margin means "depends on
#: the clock" (see ``read_params``).
Param = collections.namedtuple("Param", "kind default help low high")
PARAMS = collections.OrderedDict([
    ("arm", Param("str", "PSM1", "arm namespace: PSM1, PSM2, PSM3", None, None)),
    ("mode", Param("str", "", "hybrid, scan or drl (empty: hybrid if its policy is shipped, else scan)", None, None)),
    ("rate", Param("float", 10.0, "decisions per second (Hz)", 0.1, 1000.0)),
    ("servo_rate", Param("float", 100.0, "servo_jp setpoints per second (Hz)", 1.0, 5000.0)),
    ("config", Param("path", "", "controller config (default config/controller.yaml)", None, None)),
    ("policy", Param("path", "", "policy file of a policy mode (default: the mode's policy_path)", None, None)),
    ("safety_config", Param("path", "", "safety envelope config (default config/safety.yaml)", None, None)),
    ("episodes_config", Param("path", "", "start pose and step caps (default config/episodes.yaml)", None, None)),
    ("kinematics_config", Param("path", "", "probe transform (default config/kinematics.yaml)", None, None)),
    ("urdf", Param("path", "", "PSM URDF (default urdf/psm_prograsp_probe.urdf)", None, None)),
    ("noise", Param("str", "", "the controller's belief about the probe noise: paper, poisson or none "
                               "(empty: config/probe.yaml's)", None, None)),
    ("activity_scale", Param("opt_float", None, "believed activity scale", 0.0, 1e6)),
    ("background_scale", Param("opt_float", None, "believed background scale", 0.0, 1e6)),
    ("auto_confirm", Param("bool", False, "answer every prompt yes (mock only)", None, None)),
    ("dry_run", Param("bool", False, "compute and publish everything, never command the arm", None, None)),
    ("record_dir", Param("str", "", "where run records go (default ~/.ros/dvrk_radioguide/runs)", None, None)),
    ("register_target", Param("bool", False, "touch registration of the target", None, None)),
    ("register_param", Param("str", "/gamma_probe_sim/target", "where the registered target is written",
                             None, None)),
    ("start_joints", Param("joints", "", "start pose (6 joint values; default config/episodes.yaml)", None, None)),
    ("max_steps", Param("int", 0, "total step limit (0: the evaluation's caps)", 0, 10000000)),
    ("retract_mm", Param("float", 20.0, "retract distance along the probe axis (mm, 0: none)", 0.0, 100.0)),
    ("connect_timeout", Param("float", 10.0, "wall-clock seconds to wait for the arm and the probe", 0.1, 600.0)),
    ("move_timeout", Param("float", 30.0, "seconds a move_jp or homing may take", 1.0, 600.0)),
    ("reading_timeout", Param("float", None, "ROS seconds without a probe reading before the run aborts "
                                             "(default 1 s, 4 s on simulated time)", 0.05, 60.0)),
    ("max_js_age", Param("float", None, "oldest measured_js accepted before each command (ROS s; default "
                                        "0.2 s, 0.4 s on simulated time)", 0.005, 10.0)),
    ("max_cp_age", Param("float", None, "oldest measured_cp accepted before each command (ROS s; default "
                                        "as max_js_age)", 0.005, 10.0)),
    ("max_rejected_js", Param("int", 3, "measured_js samples rejected in a row before the run aborts", 1, 1000)),
    ("stream_margin", Param("float", None, "the last setpoint leaves this long before the reading (s; "
                                           "default 2 ms + 2 clock steps on simulated time)", 0.0, 1.0)),
    ("stream_min_spacing", Param("float", 0.5, "a late decision's setpoints may be squeezed down to this fraction "
                                               "of the nominal spacing (1: never; the envelope's speeds bound it "
                                               "too)", 0.1, 1.0)),
    ("reading_topic", Param("str", "/gamma_probe/reading", "dvrk_radioguide/ProbeReading topic", None, None)),
    ("bag", Param("bool", True, "write run.bag", None, None)),
    ("bag_joint_rate", Param("float", 100.0, "largest rate (Hz) of the measured_js samples run.bag keeps", 1.0, 10000.0)),
    ("print_every", Param("int", 1, "console line every k steps", 1, 1000000)),
])

#: Default watchdog bounds on a wall clock (s). measured_js/measured_cp arrive at 100 Hz: 0.2 s
#: is 20 missed samples (this 2-core test machine showed gaps up to ~0.14 s under load), and a
#: stale stream then stops the commands within 0.2 s + one servo period, < 3 control periods.
DEFAULT_MAX_AGE_S = 0.2
DEFAULT_READING_TIMEOUT_S = 1.0
#: On a simulated clock a busy machine stretches delays: looser defaults there.
SIM_AGE_SLACK, SIM_READING_SLACK = 2.0, 4.0


def _fail(name, problem, fix=None):
    p = PARAMS.get(name)
    hint = fix or ("set it to %s" % p.help if p else "")
    raise ParamError("parameter ~%s: %s. Fix: %s" % (name, problem, hint))


def _bool(name, value):
    if isinstance(value, bool):
        return value
    if isinstance(value, int) and value in (0, 1):
        return bool(value)
    if isinstance(value, str) and value.strip().lower() in ("true", "false", "1", "0", "yes", "no"):
        return value.strip().lower() in ("true", "1", "yes")
    _fail(name, "expected true or false, got %r" % (value,), "_%s:=true or _%s:=false" % (name, name))


def _number(name, value, p, integer=False):
    if isinstance(value, str):
        try:
            value = float(value.strip())
        except ValueError:
            _fail(name, "expected a number, got %r" % (value,))
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        _fail(name, "expected a number, got %r" % (value,))
    value = float(value)
    if not math.isfinite(value):
        _fail(name, "must be finite, got %r" % (value,))
    if integer:
        if value != int(value):
            _fail(name, "expected a whole number, got %r" % (value,))
        value = int(value)
    if (p.low is not None and value < p.low) or (p.high is not None and value > p.high):
        _fail(name, "%r is out of range [%s, %s]" % (value, p.low, p.high),
              "a value within [%s, %s] (%s)" % (p.low, p.high, p.help))
    return value


def _joints(name, value):
    if value in (None, ""):
        return None
    if isinstance(value, str):
        import yaml

        try:
            value = yaml.safe_load(value)
        except yaml.YAMLError:
            _fail(name, "cannot be read as a list: %r" % (value,), "_%s:=\"[0, 0, 0.1, 0, 0, 0]\"" % name)
    if not isinstance(value, (list, tuple)) or len(value) != 6 or any(
            isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) for v in value):
        _fail(name, "expected 6 finite joint values, got %r" % (value,), "_%s:=\"[0, 0, 0.1, 0, 0, 0]\" "
              "(rad, rad, m, rad, rad, rad) or leave it unset for config/episodes.yaml's start pose" % name)
    return [float(v) for v in value]


def read_params(private, use_sim_time=False, clock_step=0.005):
    """Every private parameter of the node, checked; ``ParamError`` names the first problem."""
    private = {} if private is None else private
    if not isinstance(private, dict):
        raise ParamError("the node's private parameters are not a mapping: %r" % (private,))
    unknown = sorted(set(private) - set(PARAMS))
    if unknown:
        name = unknown[0]
        close = difflib.get_close_matches(name, list(PARAMS), n=1)
        raise ParamError("unknown parameter ~%s%s. Fix: correct its name (known: %s) or delete it with "
                         "`rosparam delete <node name>/%s`" % (
                             name, " (did you mean ~%s?)" % close[0] if close else "",
                             ", ".join(PARAMS), name))
    out = {}
    for name, p in PARAMS.items():
        value = private.get(name, p.default)
        if p.kind == "bool":
            out[name] = _bool(name, value)
        elif p.kind in ("float", "int"):
            out[name] = None if value is None else _number(name, value, p, integer=p.kind == "int")
        elif p.kind == "opt_float":
            out[name] = None if value in (None, "") else _number(name, value, p)
        elif p.kind == "joints":
            out[name] = _joints(name, value)
        else:  # str, path
            if value is None:
                value = ""
            if isinstance(value, bool) or not isinstance(value, (str, int, float)):
                _fail(name, "expected a string, got %r" % (value,))
            out[name] = str(value).strip()
    try:
        out["arm"] = check_arm_name(out["arm"])
    except ArmNameError as exc:
        raise ParamError("parameter %s" % exc)
    if out["noise"] not in ("", "paper", "poisson", "none"):
        _fail("noise", "%r is not paper, poisson or none" % out["noise"], "_noise:=poisson (honest for a real probe), "
              "paper or none")
    if out["servo_rate"] < out["rate"]:
        _fail("servo_rate", "%g Hz is below ~rate %g Hz" % (out["servo_rate"], out["rate"]),
              "~servo_rate at least ~rate (the dVRK takes 100 Hz or more)")
    age_slack = SIM_AGE_SLACK if use_sim_time else 1.0
    if out["max_js_age"] is None:
        out["max_js_age"] = DEFAULT_MAX_AGE_S * age_slack
    if out["max_cp_age"] is None:
        out["max_cp_age"] = out["max_js_age"]
    if out["reading_timeout"] is None:
        out["reading_timeout"] = DEFAULT_READING_TIMEOUT_S * (SIM_READING_SLACK if use_sim_time else 1.0)
    if out["stream_margin"] is None:
        # A simulated clock ticks in steps: a sleep ends up to one step late, so the margin covers two.
        out["stream_margin"] = 0.002 + (2.0 * float(clock_step) if use_sim_time else 0.0)
    if not out["reading_topic"].startswith("/") and not out["reading_topic"]:
        _fail("reading_topic", "is empty", "_reading_topic:=/gamma_probe/reading")
    return out
