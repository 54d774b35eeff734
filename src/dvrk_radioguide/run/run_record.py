"""Run records of the localisation node, without ROS: the summary schema, the step log, folders.

Every run of ``hybrid_localize.py`` (aborted ones included) gets a folder under ``~record_dir``
holding ``summary.json`` (schema: ``SUMMARY_FIELDS``, documented in docs/run_records.md),
``steps.csv`` (one row per control step, ``StepLog``), ``run.bag`` and ``report.png``.
The node writes the summary with ``write_summary`` (atomically: a reader never sees half a
file); ``ros_evaluate.py`` and the tests read it back with ``read_summary`` and ``read_steps``.
"""
import collections
import csv
import datetime
import hashlib
import json
import math
import os

import numpy as np

SCHEMA_VERSION = 4
OUTCOMES = ("localized", "not_localized", "aborted")

_NUM = (int, float)
_VEC = "vec3"

#: summary.json key -> (type, required, meaning). Types: "str", "int", "float", "bool", "vec3"
#: (three floats), "dict"; None is allowed for the keys marked optional (required False).
SUMMARY_FIELDS = collections.OrderedDict([
    ("schema_version", ("int", True, "version of this schema (%d)" % SCHEMA_VERSION)),
    ("mode", ("str", True, "localisation mode: bayes, hybrid_bayes, hybrid, scan or drl")),
    ("outcome", ("str", True, "localized (the controller's own stop rule declared the source found), "
                              "not_localized (step limit or controller done without declaring) or aborted")),
    ("abort_reason", ("str", False, "why the run was aborted or stopped early (None when localized)")),
    ("abort_kind", ("str", False, "short code of an abort (ABORT_KINDS: stale_js, arm_state, envelope, "
                                  "operator...), None when the run was not aborted")),
    ("t_abort", ("float", False, "ROS time (s) at which the abort was decided, None when not aborted")),
    ("t_last_command", ("float", False, "ROS time (s) of the last servo_jp/move_jp sent to the arm, None if none")),
    ("dry_run", ("bool", True, "~dry_run: everything computed and published, nothing commanded to the arm")),
    ("phase1_steps", ("int", True, "control steps taken in Phase I (scan)")),
    ("phase2_steps", ("int", True, "control steps taken in Phase II (policy)")),
    ("steps", ("int", True, "all control steps that moved the arm")),
    ("final_tip_position", (_VEC, False, "probe tip when localisation ended, m, PSM base frame (FK of measured_js)")),
    ("estimated_target", (_VEC, False, "the controller's last source estimate, m, PSM base frame")),
    ("estimate_sigma_mm", ("float", False, "its uncertainty sqrt(trace cov), mm")),
    ("duration_s", ("float", True, "ROS time from node start to the end of the run, s (simulated under use_sim_time)")),
    ("localization_duration_s", ("float", False, "ROS time of Phase I + Phase II, s")),
    ("wall_duration_s", ("float", True, "wall-clock time of the whole run, s")),
    ("started_at", ("str", True, "wall-clock start, ISO 8601 local time")),
    ("arm", ("str", True, "arm name, e.g. PSM1")),
    ("frame_id", ("str", True, "frame of every position, e.g. PSM1_base")),
    ("rate_hz", ("float", True, "decision rate asked for (~rate)")),
    ("servo_rate_hz", ("float", True, "servo_jp streaming rate (~servo_rate)")),
    ("use_sim_time", ("bool", True, "whether the run used simulated time")),
    ("config_path", ("str", True, "controller config file")),
    ("config_sha256", ("str", True, "SHA-256 of that file")),
    ("controller_config", ("dict", False, "the controller config as the run resolved it: every section, defaults "
                                          "filled in (the Bayesian prior and searcher settings, the policy path)")),
    ("policy_path", ("str", False, "policy file of the mode (None for scan)")),
    ("policy_sha256", ("str", False, "SHA-256 of the policy file (None for scan)")),
    ("start_joints", ("list", True, "start joint configuration")),
    ("registered_target", (_VEC, False, "target registered by touch (m, PSM base frame), None if not")),
    ("cycle_period", ("dict", False, "decision period statistics, ms: mean, std, p99, max, n")),
    ("decision_time", ("dict", False, "controller.act compute time, ms: mean, p99, max")),
    ("safety", ("dict", False, "envelope counts: node_checked, node_clipped, node_refused (the node's last "
                               "gate), setpoints_checked (per servo_jp), stream_retimed, settle_waits, "
                               "jump_fraction_max (the first setpoints' largest share of the servo-jump "
                               "limit), controller_ok/clipped/refused")),
    ("rejected_js", ("dict", False, "measured_js samples rejected by the node, by reason (non_finite, "
                                    "wrong_length, bad_names, time_backwards), and rejected_cp")),
    ("probe_config_path", ("str", False, "probe model file the controller believed (~probe_config)")),
    ("probe_config_sha256", ("str", False, "SHA-256 of that file")),
    ("instrument", ("str", False, "the instrument the kinematics were built for (~instrument)")),
    ("kinematics_check", ("dict", False, "start-up check of our FK against the console's local/measured_cp: "
                                         "instrument, samples, position_error_mm, rotation_error_deg, ok")),
    ("files", ("dict", True, "files of this record: bag, steps, report (names in the folder)")),
])

#: Keys added after schema version 1: key -> (the version that added it, its default). An older
#: summary (a record written before) may lack them.
ADDED = {"abort_kind": (2, None), "t_abort": (2, None), "t_last_command": (2, None), "dry_run": (2, False),
         "safety": (2, None), "rejected_js": (2, None), "kinematics_check": (3, None), "probe_config_path": (3, None),
         "probe_config_sha256": (3, None), "instrument": (3, None), "controller_config": (4, None)}

#: ``abort_kind`` codes: kind -> meaning (docs/localize_node.md, "Faults and aborts").
ABORT_KINDS = collections.OrderedDict([
    ("startup", "bad parameters or files at start-up (exit 2, nothing moved)"),
    ("no_arm", "the arm namespace does not answer (exit 2)"),
    ("no_probe", "no publisher of the probe readings (exit 2)"),
    ("dry_run_not_ready", "dry run with an arm that is not ENABLED and homed (exit 2)"),
    ("kinematics", "our kinematics and the console's local/measured_cp disagree: another instrument, another "
                   "kinematics file (exit 2, before anything moved)"),
    ("operator", "the operator stopped the run: no, Ctrl+C, Ctrl+D, shutdown (exit 3)"),
    ("arm_state", "operating_state left ENABLED (FAULT, DISABLED, PAUSED) (exit 4)"),
    ("not_homed", "is_homed went false (exit 4)"),
    ("arm_error", "a new error text, or a warning that the arm is not ready (exit 4)"),
    ("stale_js", "measured_js older than ~max_js_age (exit 4)"),
    ("stale_cp", "measured_cp older than ~max_cp_age (exit 4)"),
    ("stale_cps", "no probe reading for ~reading_timeout (exit 4)"),
    ("bad_js", "measured_js rejected (NaN/inf, wrong length or names) persistently (exit 4)"),
    ("time_backwards", "measured_js stamps going backwards, persistently (exit 4)"),
    ("envelope", "the safety envelope refused a command (exit 4)"),
    ("servo_jump", "a setpoint the arm could not follow within its PID tolerance (exit 4)"),
    ("move_failed", "a move_jp/enable/home did not finish or did not arrive (exit 4)"),
    ("internal", "an unexpected error in the node (exit 4)"),
])


class RunRecordError(ValueError):
    """A summary or step log that does not follow the schema."""


def file_sha256(path):
    """Hex SHA-256 of a file's bytes."""
    digest = hashlib.sha256()
    with open(path, "rb") as stream:
        for block in iter(lambda: stream.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def new_record_dir(base, mode, when=None):
    """Create and return a fresh folder ``base/YYYYmmdd-HHMMSS_<mode>`` (``_2``, ``_3``... if taken)."""
    when = datetime.datetime.now() if when is None else when
    base = os.path.abspath(os.path.expanduser(base))
    os.makedirs(base, exist_ok=True)
    stem = "%s_%s" % (when.strftime("%Y%m%d-%H%M%S"), mode)
    for k in range(1, 1000):
        path = os.path.join(base, stem if k == 1 else "%s_%d" % (stem, k))
        try:
            os.mkdir(path)
            return path
        except FileExistsError:
            continue
    raise RunRecordError("no free record folder name under %s for %s" % (base, stem))


def _check_value(key, kind, value):
    if kind == "str":
        ok = isinstance(value, str)
    elif kind == "int":
        ok = isinstance(value, int) and not isinstance(value, bool)
    elif kind == "float":
        ok = isinstance(value, _NUM) and not isinstance(value, bool) and math.isfinite(value)
    elif kind == "bool":
        ok = isinstance(value, bool)
    elif kind == _VEC:
        ok = (isinstance(value, (list, tuple)) and len(value) == 3
              and all(isinstance(v, _NUM) and not isinstance(v, bool) and math.isfinite(v) for v in value))
    elif kind == "list":
        ok = isinstance(value, (list, tuple))
    else:
        ok = isinstance(value, dict)
    if not ok:
        raise RunRecordError("summary key %r must be %s, got %r" % (key, kind, value))


def validate_summary(summary):
    """Raise ``RunRecordError`` unless ``summary`` follows ``SUMMARY_FIELDS``; returns it."""
    if not isinstance(summary, dict):
        raise RunRecordError("a summary must be a dict, got %s" % type(summary).__name__)
    unknown = sorted(set(summary) - set(SUMMARY_FIELDS))
    if unknown:
        raise RunRecordError("unknown summary key(s) %s" % unknown)
    version = summary.get("schema_version")
    old = version == 1
    for key, (kind, required, _) in SUMMARY_FIELDS.items():
        if key not in summary:
            if key in ADDED and isinstance(version, int) and version < ADDED[key][0]:
                continue
            raise RunRecordError("summary key %r is missing" % key)
        value = summary[key]
        if value is None:
            if required:
                raise RunRecordError("summary key %r may not be None" % key)
            continue
        _check_value(key, kind, value)
    if summary["outcome"] not in OUTCOMES:
        raise RunRecordError("outcome must be one of %s, got %r" % (list(OUTCOMES), summary["outcome"]))
    if summary["outcome"] != "localized" and not summary["abort_reason"]:
        raise RunRecordError("outcome %r needs an abort_reason" % summary["outcome"])
    kind = summary.get("abort_kind")
    if kind is not None and kind not in ABORT_KINDS:
        raise RunRecordError("abort_kind must be one of %s, got %r" % (list(ABORT_KINDS), kind))
    if summary["outcome"] == "aborted" and not old and kind is None:
        raise RunRecordError("an aborted run needs an abort_kind")
    return summary


def _plain(value):
    """numpy scalars/arrays to JSON types; non-finite floats to None."""
    if isinstance(value, np.ndarray):
        return [_plain(v) for v in value.tolist()]
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    if isinstance(value, dict):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def make_summary(**values):
    """A validated summary dict in schema order (numpy values converted, schema_version set)."""
    values = dict(values)
    values.setdefault("schema_version", SCHEMA_VERSION)
    for key, (since, default) in ADDED.items():
        if values["schema_version"] >= since:
            values.setdefault(key, default)
    summary = collections.OrderedDict((k, _plain(values[k])) for k in SUMMARY_FIELDS if k in values)
    for k in values:
        if k not in SUMMARY_FIELDS:
            summary[k] = values[k]
    return validate_summary(summary)


def write_summary(folder, summary):
    """Validate and write ``folder/summary.json`` atomically; returns its path."""
    validate_summary(summary)
    path = os.path.join(folder, "summary.json")
    tmp = path + ".tmp"
    with open(tmp, "w") as stream:
        json.dump(summary, stream, indent=2)
        stream.write("\n")
    os.replace(tmp, path)
    return path


def read_summary(folder_or_path):
    """Read and validate a summary.json (a folder or the file)."""
    path = folder_or_path
    if os.path.isdir(path):
        path = os.path.join(path, "summary.json")
    with open(path) as stream:
        return validate_summary(json.load(stream))


#: steps.csv columns: one row per control step that moved the arm, taken from the observation
#: that followed the move (as the batched evaluation scores the pose after each step).
#: The columns of records written before the reading's counts and the posterior were logged
#: (``read_steps`` still reads them; the newer columns come back as NaN).
STEP_COLUMNS_V1 = (
    ["step", "phase", "t_decision", "t_obs", "wall_decision", "decision_ms"]
    + ["q%d" % i for i in range(6)] + ["tip_x", "tip_y", "tip_z", "axis_x", "axis_y", "axis_z"]
    + ["cps_raw", "cps_filtered", "est_x", "est_y", "est_z", "est_angle_deg", "est_distance_mm", "localized"]
)
#: ... and the reading's raw counts and dwell (NaN where the probe gives none) and the Bayesian
#: posterior's 95 % radius (mm; NaN for the modes without a posterior).
STEP_COLUMNS = STEP_COLUMNS_V1 + ["counts", "dwell_s", "posterior_r95_mm"]

#: Columns that are times in seconds (ROS time, wall clock).
TIME_COLUMNS = ("t_decision", "t_obs", "wall_decision")


class StepLog(object):
    """Rows of ``STEP_COLUMNS`` kept in memory (a run is at most a few thousand steps)."""

    def __init__(self):
        self.rows = []

    def append(self, **row):
        missing = [c for c in STEP_COLUMNS if c not in row]
        extra = sorted(set(row) - set(STEP_COLUMNS))
        if missing or extra:
            raise RunRecordError("step row: missing %s, unknown %s" % (missing, extra))
        self.rows.append([row[c] for c in STEP_COLUMNS])

    def __len__(self):
        return len(self.rows)

    def column(self, name):
        i = STEP_COLUMNS.index(name)
        return np.array([r[i] for r in self.rows], dtype=float)

    def arrays(self):
        """{column: numpy array} (empty arrays when there are no rows)."""
        return {c: self.column(c) for c in STEP_COLUMNS}

    def write_csv(self, path):
        # Times to the microsecond (wall-clock epoch seconds need 16 digits), the rest to 9.
        formats = ["%.6f" if c in TIME_COLUMNS else "%.9g" for c in STEP_COLUMNS]
        with open(path, "w", newline="") as stream:
            writer = csv.writer(stream)
            writer.writerow(STEP_COLUMNS)
            for row in self.rows:
                writer.writerow(["" if (isinstance(v, float) and not math.isfinite(v)) else
                                 (f % v if isinstance(v, float) else v) for f, v in zip(formats, row)])
        return path


def read_steps(path):
    """steps.csv as {column: float array} (empty fields are NaN)."""
    with open(path, newline="") as stream:
        reader = csv.reader(stream)
        header = next(reader)
        if header not in (STEP_COLUMNS, STEP_COLUMNS_V1):
            raise RunRecordError("%s: unexpected columns %s" % (path, header))
        rows = [[float(v) if v != "" else float("nan") for v in r] for r in reader]
    data = np.array(rows, dtype=float).reshape(len(rows), len(header))
    out = {c: np.full(len(rows), np.nan) for c in STEP_COLUMNS}
    out.update({c: data[:, i] for i, c in enumerate(header)})
    return out


def period_stats(times_s):
    """Period statistics (ms) of a sequence of event times (s): mean, std, p99, max, n (None if < 2)."""
    t = np.asarray(times_s, dtype=float)
    if t.size < 2:
        return None
    d = np.diff(t) * 1e3
    return {"mean": float(d.mean()), "std": float(d.std()), "p99": float(np.percentile(d, 99)),
            "max": float(d.max()), "min": float(d.min()), "n": int(d.size)}


#: ``score_record``'s end reasons, the evaluation's codes (evaluation.END_DONE, END_FAULT, END_CAP).
END_DONE, END_FAULT, END_CAP = 0, 1, 2


def score_record(summary, steps, target, start_tip, radius_mm=5.0, max_phase1_steps=1000, max_phase2_steps=150,
                 max_steps=None):
    """Score one run record against the true source as the batched evaluation scores an episode.

    ``steps``: ``read_steps`` arrays (the pose after each step); ``target`` and ``start_tip``
    (3,) m. Success: the tip within ``radius_mm`` after some step, counting at most
    ``max_phase1_steps`` / ``max_phase2_steps`` steps per phase and, unless None, ``max_steps``
    in all (a mode judged by probe time: its budget); Phase I/II steps and all steps
    (``hit_steps``, the probe time of the hit in control periods) to the first such step; the
    declaration (outcome localized) judged at the last observed pose. Returns a dict.
    """
    target = np.asarray(target, dtype=float)
    phase = np.asarray(steps.get("phase", []), dtype=float)
    n = phase.size
    if n:
        tips = np.stack([steps["tip_x"], steps["tip_y"], steps["tip_z"]], -1)
        d = 1e3 * np.linalg.norm(tips - target, axis=1)
    else:
        d = np.zeros(0)
    p1 = np.cumsum(phase == 0)
    p2 = np.cumsum(phase == 1)
    ok = (d <= radius_mm) & (p1 <= max_phase1_steps) & (p2 <= max_phase2_steps)
    if max_steps is not None:
        ok &= np.arange(1, n + 1) <= max_steps
    hit = bool(ok.any())
    first = int(np.argmax(ok)) if hit else None
    d_start = 1e3 * float(np.linalg.norm(np.asarray(start_tip, dtype=float) - target))
    declared = summary["outcome"] == "localized"
    last_d = float(d[-1]) if n else d_start
    reason = summary.get("abort_reason") or ""
    if summary["outcome"] == "aborted":
        end = END_FAULT
    elif "step limit" in reason:
        end = END_CAP
    else:
        end = END_DONE
    final = summary.get("final_tip_position")
    return {
        "success": hit, "hit_phase1": int(p1[first]) if hit else 0, "hit_phase2": int(p2[first]) if hit else 0,
        "hit_steps": first + 1 if hit else 0,
        "declared": declared, "declared_distance_mm": last_d if declared else float("nan"),
        "end_reason": end, "steps": int(summary["steps"]), "phase1_steps": int(summary["phase1_steps"]),
        "phase2_steps": int(summary["phase2_steps"]),
        "min_distance_mm": float(min(d.min(), d_start)) if n else d_start,
        "final_distance_mm": float("nan") if final is None else 1e3 * float(np.linalg.norm(np.asarray(final) - target)),
    }
