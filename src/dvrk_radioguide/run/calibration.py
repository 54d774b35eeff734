"""Probe calibration by the robot, the paper's protocol: ``rosrun dvrk_radioguide calibrate_probe.py``.

The paper fitted l, C1 and C2 of its probe from readings at 40 positions around a check source:
the probe pointing at the source, 5 to 45 mm away along its axis in 5 mm steps with 0 to 15 mm
lateral offsets, and 1 to 4 mm on the axis. A user has to do the same for their own probe before
any localisation can be trusted; the robot does it:

1. the flow of the localisation node (connections, enable, the kinematics check, homing, every
   move asked first, Ctrl+C holds the arm, a record folder);
2. the source: touched with the probe tip (``~source`` empty: the operator puts the tip on the
   source by hand with the clutch, the probe pointing at it, and the tip's FK is the source), or
   given as ``~source:="[x, y, z]"`` in the arm's base frame (then the probe keeps the orientation it
   has after homing);
3. the positions: each a translation of that probe pose (the axis unchanged), ``height`` back
   along the axis and ``lateral`` across it; reached by KDL IK within the joint limits and checked
   by the safety envelope, which boxes them around the source; a position that cannot be reached
   is skipped and said so;
4. at each position the probe dwells until it has about ``~target_counts`` counts (the dwell planned
   from the believed model, between ``~min_dwell_s`` and ``~max_dwell_s``), so each rate is known to
   about 1/sqrt(target_counts) where the signal allows: Poisson counting is the precision;
5. the fit: ``probe_fit.fit_probe_counts``, the exact Poisson likelihood of the raw counts, with r
   too where the data determine it (``~fit_r``: auto fits r and keeps it when its standard error is
   under a quarter of it); d and alpha from the measured pose (FK of measured_js) at each position.

Outputs in the record folder, and the probe file also at ``~out``: ``probe.yaml`` (the node and
``gamma_probe_sim.py`` take it as ``~probe_config``: the fitted ``probe_model``, the ``noise`` and
``kalman`` sections of the believed file), ``calibration.csv`` (the raw counts per position) and
``calibration.png`` (the fit against the data, and the residuals).
"""
import collections
import csv
import datetime
import math
import os

import numpy as np
import yaml

from .. import config as cfg_mod
from ..config import Field, ParamError
from ..probe.probe_config import load_probe_config
from ..probe.probe_fit import fit_probe_counts, paper_protocol_positions
from ..probe.probe_model import expected_cps_dist_angle
from ..robot.kinematics import IKError
from .localize_run import LocalizeRun
from .operator_console import format_vector_mm
from .outcomes import EXIT_ROBOT
from .params import PARAMS, read_params

#: The calibration's own parameters (the node's are taken too: arm, timeouts, probe_config...).
CALIBRATION_PARAMS = collections.OrderedDict([
    ("out", Field(str, "", "where the fitted probe file goes besides the record folder (empty: the record only)")),
    ("source", Field(list, None, "the check source (x, y, z) in the arm's base frame (m); empty: touch it with "
                                 "the probe tip", length=3, optional=True)),
    ("target_counts", Field(int, 400, "counts to collect per position (their sqrt is the precision)", 1, 10 ** 7)),
    ("min_dwell_s", Field(float, 1.0, "shortest dwell per position (s)", 0.1, 3600.0)),
    ("max_dwell_s", Field(float, 30.0, "longest dwell per position (s)", 0.1, 36000.0)),
    ("settle_s", Field(float, 0.3, "wait after each move before counting (s)", 0.0, 60.0)),
    ("fit_r", Field(str, "auto", "fit r too: auto (kept where the data determine it), true or false",
                    choices=("auto", "true", "false"))),
    ("positions", Field(str, "paper", "paper (the paper's 40 positions) or quick (12 of them)",
                        choices=("paper", "quick"))),
])

#: A fitted r is kept (``fit_r: auto``) when its standard error is below this fraction of it.
R_RELATIVE_ERROR = 0.25

#: One row of calibration.csv.
CSV_COLUMNS = ("position", "height_mm", "lateral_mm", "distance_mm", "angle_deg", "counts", "dwell_s", "cps",
               "readings", "tip_x", "tip_y", "tip_z", "q0", "q1", "q2", "q3", "q4", "q5")

PlannedPosition = collections.namedtuple("PlannedPosition", "index height_mm lateral_mm pose q dwell_s reason")


def read_calibration_params(private, use_sim_time=False, clock_step=0.005):
    """The node's parameters and the calibration's, each checked; ``ParamError`` names the first problem."""
    private = dict(private or {})
    own = {k: private.pop(k) for k in list(private) if k in CALIBRATION_PARAMS}
    unknown = sorted(k for k in private if k not in PARAMS)
    if unknown:
        known = list(PARAMS) + list(CALIBRATION_PARAMS)
        raise ParamError("unknown parameter ~%s%s. Fix: correct its name (calibrate_probe.py knows %s)"
                         % (unknown[0], cfg_mod.did_you_mean(unknown[0], known, "~"), ", ".join(known)))
    private.setdefault("mode", "scan")  # no policy needed: the run's controller is never asked
    params = read_params(private, use_sim_time, clock_step)
    for name, field in CALIBRATION_PARAMS.items():
        params[name] = field.param(name, own.get(name, cfg_mod.NOT_GIVEN), params,
                                   cfg_mod.Clock(use_sim_time, clock_step))
    if params["max_dwell_s"] < params["min_dwell_s"]:
        raise ParamError("parameter ~max_dwell_s: %g s is below ~min_dwell_s %g s. Fix: ~max_dwell_s at least "
                         "~min_dwell_s" % (params["max_dwell_s"], params["min_dwell_s"]))
    return params


def protocol_positions(which="paper"):
    """(height mm, lateral mm) pairs in the order visited: near to far, serpentine across."""
    heights, laterals = paper_protocol_positions()
    pairs = list(zip(heights.tolist(), laterals.tolist()))
    if which == "quick":
        pairs = [(h, x) for h, x in pairs if h in (1.0, 2.0, 5.0, 15.0, 25.0, 35.0) and x in (0.0, 10.0)]
    out, flip = [], False
    for h in sorted({h for h, _ in pairs}):
        row = sorted(x for hh, x in pairs if hh == h)
        out += [(h, x) for x in (row[::-1] if flip else row)]
        flip = not flip
    return out


def planned_dwell(expected_cps, target_counts, min_s, max_s):
    """Seconds to expect ``target_counts`` counts at ``expected_cps``, within [min_s, max_s]."""
    if not expected_cps > 0:
        return float(max_s)
    return float(min(max(target_counts / expected_cps, min_s), max_s))


def position_pose(reference, source, height_mm, lateral_mm):
    """The probe pose (4, 4) ``height`` back from ``source`` along the reference axis and
    ``lateral`` along the reference x axis, with the reference orientation."""
    pose = np.array(reference, dtype=float)
    pose[:3, 3] = np.asarray(source, float) - 1e-3 * height_mm * pose[:3, 2] + 1e-3 * lateral_mm * pose[:3, 0]
    return pose


def measured_geometry(tip, axis, source):
    """(d mm, alpha rad) of the source seen from the probe tip (the paper's d and alpha)."""
    offset = np.asarray(source, float) - np.asarray(tip, float)
    d = float(np.linalg.norm(offset))
    if d < 1e-12:
        return 0.0, 0.0
    return 1e3 * d, float(math.acos(float(np.clip(offset.dot(axis) / (d * np.linalg.norm(axis)), -1.0, 1.0))))


def fit_counts(rows, initial, fit_r="auto"):
    """The fit of the collected rows: (FitResult, note on r)."""
    d = np.array([r["distance_mm"] for r in rows])
    alpha = np.radians([r["angle_deg"] for r in rows])
    counts = np.array([r["counts"] for r in rows])
    dwell = np.array([r["dwell_s"] for r in rows])
    if fit_r in ("auto", "true"):
        with_r = fit_probe_counts(d, alpha, counts, dwell, initial=initial, fit_r=True)
        err = with_r.stderr["r_mm"]
        determined = with_r.success and math.isfinite(err) and err < R_RELATIVE_ERROR * with_r.params.r_mm
        if fit_r == "true" or determined:
            return with_r, "r fitted (+- %.2f mm)" % err
        note = "r held at %.2f mm: the data do not determine it (its fit gave %.2f +- %.2f mm)" % (
            initial.r_mm, with_r.params.r_mm, err)
    else:
        note = "r held at %.2f mm (~fit_r false)" % initial.r_mm
    return fit_probe_counts(d, alpha, counts, dwell, initial=initial, fit_r=False), note


def probe_yaml_text(result, base_config, note, header):
    """probe.yaml: the fitted probe_model with the believed file's noise and kalman sections."""
    sections = load_probe_config(base_config)
    p = result.params
    sections["probe_model"] = {"l_mm": float(p.l_mm), "c1": float(p.c1), "c2": float(p.c2), "r_mm": float(p.r_mm),
                               "activity_scale": 1.0, "background_scale": 1.0}
    lines = ["# %s" % line for line in header] + [
        "# Fit (exact Poisson likelihood of the raw counts, %d positions): %s" % (len(result.measured), note),
    ]
    for name in ("l_mm", "c1", "c2", "r_mm"):
        if name in result.fitted:
            lines.append("#   %s = %.4f +- %.4f" % (name, getattr(p, name), result.stderr[name]))
    lines.append("# activity_scale 1 is the check source used here; a localisation estimates its own.")
    return "\n".join(lines) + "\n" + yaml.safe_dump(sections, sort_keys=False)


def write_calibration_csv(path, rows):
    with open(path, "w", newline="") as stream:
        writer = csv.DictWriter(stream, fieldnames=CSV_COLUMNS)
        writer.writeheader()
        for row in rows:
            writer.writerow({k: ("%.9g" % v if isinstance(v, float) else v) for k, v in row.items()})


def write_calibration_report(path, rows, result, title):
    """calibration.png: measured against fitted rates (counting error bars) and the residuals."""
    import matplotlib  # optional and heavy: only the report needs it

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    measured = np.array([r["cps"] for r in rows])
    dwell = np.array([r["dwell_s"] for r in rows])
    d = np.array([r["distance_mm"] for r in rows])
    predicted = result.predicted
    err = np.sqrt(np.maximum(predicted, 1e-12) / dwell)
    fig, (ax, ax_res) = plt.subplots(1, 2, figsize=(10, 4.5))
    ax.errorbar(predicted, measured, yerr=err, fmt="o", ms=4, capsize=2, label="positions (+- Poisson sd)")
    top = 1.1 * max(measured.max(), predicted.max())
    ax.plot([0, top], [0, top], "k--", lw=1, label="measured = fitted")
    ax.set_xlabel("fitted rate (cps)")
    ax.set_ylabel("measured rate (cps)")
    ax.set_xscale("symlog", linthresh=1.0)
    ax.set_yscale("symlog", linthresh=1.0)
    ax.legend(fontsize=8, loc="upper left")
    ax.set_title(title, fontsize=9)
    ax_res.axhline(0.0, color="k", lw=1)
    ax_res.plot(d, (measured - predicted) / err, "o", ms=4)
    ax_res.set_xlabel("distance to the source (mm)")
    ax_res.set_ylabel("residual (Poisson sd)")
    ax_res.set_title("residuals", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


class CalibrationRun(LocalizeRun):
    """The calibration on the localisation node's flow (same set-up, watchdogs, prompts, record)."""

    record_name = "calibration"
    step_record = False  # its record is calibration.csv and calibration.png

    def __init__(self, setup, transport, **kw):
        super().__init__(setup, transport, **kw)
        self.rows = []
        self.fit = None
        self.written = []

    def body(self):
        self.check_connections()
        self.enable_and_home()
        source, reference = self.locate_source()
        plan = self.plan(source, reference)
        reachable = [pos for pos in plan if pos.q is not None]
        self.say("[calibrate] %d positions planned, %d reachable; about %.0f s of counting" % (
            len(plan), len(reachable), sum(pos.dwell_s for pos in reachable)))
        for pos in plan:
            if pos.q is None:
                self.say("[calibrate] position %d (%.1f mm back, %.1f mm across) skipped: %s" % (
                    pos.index, pos.height_mm, pos.lateral_mm, pos.reason))
        for k, pos in enumerate(reachable, start=1):
            self.visit(k, len(reachable), pos, source)
        if len(self.rows) < 5:
            raise self._abort("only %d calibration positions were measured; a fit needs more" % len(self.rows),
                              EXIT_ROBOT, "move_failed")
        self.final_tip = self.tip_now()[0]
        self.fit_and_write(source)
        return "localized", None

    def locate_source(self):
        """(source (3,), reference probe pose (4, 4)): touched, or ``~source``."""
        s, p = self.setup, self.setup.params
        q = self.measured_q()
        if p["source"] is not None:
            source = np.asarray(p["source"], dtype=float)
            how = "given (~source)"
        else:
            self.set_status(state="confirm_register")
            self.confirm("Touch the check source: put the probe tip on it by hand (the arm's clutch), the probe "
                         "pointing at it, then answer y. The node moves nothing here; the tip's position is the "
                         "source. Answer n or press Ctrl+C to stop.")
            q = self.measured_q()
            source = s.kdl.probe_tip_axis(q)[0]
            how = "touched"
        reference = s.kdl.probe_pose(q)
        self.registered = source
        self.source_how = how
        self.say("[calibrate] source %s at %s (%s frame)" % (how, format_vector_mm(source), s.frame))
        return source, reference

    def plan(self, source, reference):
        s, p = self.setup, self.setup.params
        believed = s.probe_params.replace(activity_scale=1.0, background_scale=1.0)
        # The envelope boxes every position around the source, the probe axis as registered.
        self.envelope.set_box(source, reference[:3, 2])
        seed = self.measured_q()
        out = []
        for index, (h, x) in enumerate(protocol_positions(p["positions"]), start=1):
            pose = position_pose(reference, source, h, x)
            d, alpha = math.hypot(h, x), math.atan2(abs(x), h)
            dwell = planned_dwell(float(expected_cps_dist_angle(d, alpha, believed)), p["target_counts"],
                                  p["min_dwell_s"], p["max_dwell_s"])
            try:
                q = s.kdl.ik_probe(pose, seed)
            except IKError as exc:
                out.append(PlannedPosition(index, h, x, pose, None, dwell, "not reachable (%s)" % exc))
                continue
            reason = self.envelope.check_setpoint(None, q)
            if reason is not None:
                out.append(PlannedPosition(index, h, x, pose, None, dwell, "the safety envelope refuses it (%s)"
                                           % reason))
                continue
            out.append(PlannedPosition(index, h, x, pose, q, dwell, None))
            seed = q
        return out

    def visit(self, k, n, pos, source):
        s, p, t = self.setup, self.setup.params, self.transport
        tip_now = s.kdl.probe_tip_axis(self.measured_q())[0]
        self.set_status(state="confirm_position", step=k, of=n)
        self.confirm("Calibration position %d/%d: the probe tip %.1f mm back from the source along the probe axis and "
                     "%.1f mm across. THE ARM MOVES with move_jp: the tip goes from %s to %s (%.1f mm away), then "
                     "counts for about %.0f s. Ctrl+C during the move sends hold." % (
                         k, n, pos.height_mm, pos.lateral_mm, format_vector_mm(tip_now),
                         format_vector_mm(pos.pose[:3, 3]), 1e3 * np.linalg.norm(pos.pose[:3, 3] - tip_now),
                         pos.dwell_s))
        self.set_status(state="moving", step=k, of=n)
        self._move(pos.q, "the move to calibration position %d" % pos.index)
        self.moved += 1
        settle_until = t.now() + p["settle_s"]
        counts = dwell = 0.0
        readings = 0
        self.set_status(state="counting", step=k, of=n)
        while dwell < pos.dwell_s - 1e-9:
            reading = self.wait_reading(settle_until, "calibration position %d" % pos.index)
            # A reading without counts (a rate-only driver, or the paper-like simulation) counts as
            # its rate times its dwell.
            counts += reading.counts if (reading.counts > 0 or reading.cps == 0) else reading.cps * reading.dwell_s
            dwell += reading.dwell_s
            readings += 1
        q = self.measured_q()
        tip, axis = s.kdl.probe_tip_axis(q)
        d, alpha = measured_geometry(tip, axis, source)
        row = collections.OrderedDict([
            ("position", pos.index), ("height_mm", pos.height_mm), ("lateral_mm", pos.lateral_mm),
            ("distance_mm", d), ("angle_deg", math.degrees(alpha)), ("counts", float(counts)), ("dwell_s", dwell),
            ("cps", counts / dwell), ("readings", readings)])
        row.update(("tip_%s" % c, float(v)) for c, v in zip("xyz", tip))
        row.update(("q%d" % i, float(v)) for i, v in enumerate(q))
        self.rows.append(row)
        self.say("[calibrate] position %d/%d: %.1f mm, %.1f deg: %d counts in %.1f s = %.2f cps" % (
            k, n, d, math.degrees(alpha), counts, dwell, counts / dwell))

    def fit_and_write(self, source):
        s, p = self.setup, self.setup.params
        initial = s.probe_params.replace(activity_scale=1.0, background_scale=1.0)
        self.fit, note = fit_counts(self.rows, initial, p["fit_r"])
        fitted = self.fit.params
        self.say("[calibrate] fit: l %.2f mm, C1 %.2f, C2 %.3f cps, r %.2f mm; %s" % (
            fitted.l_mm, fitted.c1, fitted.c2, fitted.r_mm, note))
        header = ["Probe calibration by the robot (calibrate_probe.py), %s" % datetime.datetime.now().isoformat(
                  timespec="seconds"),
                  "arm %s, instrument %s, source %s %s (%s frame)" % (
                      s.arm_name, s.instrument, self.source_how, format_vector_mm(source), s.frame),
                  "%d positions, %d counts in %.0f s; believed model before: %s" % (
                      len(self.rows), sum(r["counts"] for r in self.rows), sum(r["dwell_s"] for r in self.rows),
                      s.probe_config)]
        text = probe_yaml_text(self.fit, s.probe_config, note, header)
        targets = [os.path.join(self.record_dir, "probe.yaml")]
        if p["out"]:
            targets.append(os.path.abspath(os.path.expanduser(p["out"])))
        for path in targets:
            with open(path, "w") as stream:
                stream.write(text)
            load_probe_config(path)  # the node and the simulated probe will read it: check it now
            self.written.append(path)
        write_calibration_csv(os.path.join(self.record_dir, "calibration.csv"), self.rows)
        try:
            write_calibration_report(os.path.join(self.record_dir, "calibration.png"), self.rows, self.fit,
                                     "l=%.2f mm, C1=%.2f, C2=%.3f, r=%.2f mm (%s)" % (
                                         fitted.l_mm, fitted.c1, fitted.c2, fitted.r_mm, note))
        except Exception as exc:  # a plot must never hide the fit
            self.transport.log_warning("calibration.png not written: %s" % exc)
        self.say("[calibrate] wrote %s" % ", ".join(self.written))

    def finish(self, outcome, reason, kind=None, t_abort=None):
        if self.rows and self.fit is None:  # aborted: keep what was measured
            write_calibration_csv(os.path.join(self.record_dir, "calibration.csv"), self.rows)
        return super().finish(outcome, reason, kind, t_abort)
