"""Fitting the probe model to calibration measurements, as the paper did (its Sec. on the model).

A calibration CSV has the header ``distance_mm,lateral_mm,cps`` (more columns are ignored): the
probe points straight down at a point source, ``distance_mm`` is the height h above it and
``lateral_mm`` the horizontal offset x, so d = sqrt(h^2 + x^2) and alpha = atan(|x| / h).
``fit_probe_model`` fits l, C1, C2 (and r with ``fit_r``) by scipy's least_squares and reports
RMSE and R^2; ``make_synthetic_calibration`` simulates the paper's protocol.
"""
import argparse
import csv
import math
import sys

import numpy as np
from scipy.optimize import least_squares

from ..config import ConfigError
from .counting_noise import NoiseModel
from .probe_model import ProbeModelError, ProbeParams, expected_cps_dist_angle

COLUMNS = ("distance_mm", "lateral_mm", "cps")


class CalibrationError(ValueError):
    """A calibration file that cannot be used; names the line (1 = header) and the column."""

    def __init__(self, path, line, column, problem):
        where = str(path) if line is None else "%s, line %d" % (path, line)
        if column is not None:
            where += ", column %r" % column
        ValueError.__init__(self, "%s: %s" % (where, problem))
        self.path, self.line, self.column, self.problem = path, line, column, problem


class CalibrationData:
    """Calibration positions and mean readings, arrays of equal length (mm, mm, cps)."""

    def __init__(self, distance_mm, lateral_mm, cps):
        self.distance_mm = np.asarray(distance_mm, dtype=float)
        self.lateral_mm = np.asarray(lateral_mm, dtype=float)
        self.cps = np.asarray(cps, dtype=float)
        if not (self.distance_mm.shape == self.lateral_mm.shape == self.cps.shape) or self.cps.ndim != 1:
            raise ValueError("calibration arrays must be 1-D and of equal length")

    def __len__(self):
        return len(self.cps)

    def geometry(self):
        """(d_mm, alpha_rad) of every position."""
        return calibration_geometry(self.distance_mm, self.lateral_mm)


def calibration_geometry(distance_mm, lateral_mm):
    """Probe axis vertical above the source: d = sqrt(h^2 + x^2), alpha = atan(|x| / h)."""
    h = np.asarray(distance_mm, dtype=float)
    x = np.abs(np.asarray(lateral_mm, dtype=float))
    return np.hypot(h, x), np.arctan2(x, h)


def read_calibration_csv(path):
    """Read a calibration CSV; raises CalibrationError naming the line and column of a fault."""
    try:
        with open(path, newline="", encoding="utf-8-sig") as stream:
            rows = list(csv.reader(stream))
    except (IOError, OSError) as exc:
        raise CalibrationError(path, None, None, "cannot read the file (%s)" % exc)
    except (csv.Error, UnicodeDecodeError) as exc:
        raise CalibrationError(path, None, None, "not a readable CSV file (%s)" % exc)
    if not rows or not any(cell.strip() for cell in rows[0]):
        raise CalibrationError(path, 1, None, "empty file; expected the header %s" % ",".join(COLUMNS))
    header = [cell.strip() for cell in rows[0]]
    missing = [c for c in COLUMNS if c not in header]
    if missing:
        raise CalibrationError(path, 1, missing[0], "missing column (header is %s, needs %s)"
                               % (",".join(header), ",".join(COLUMNS)))
    index = {c: header.index(c) for c in COLUMNS}
    values = {c: [] for c in COLUMNS}
    for line, row in enumerate(rows[1:], start=2):
        if not any(cell.strip() for cell in row):
            continue  # blank lines are allowed
        if len(row) != len(header):
            first_absent = header[len(row)] if len(row) < len(header) else None
            raise CalibrationError(path, line, first_absent, "%d fields, the header has %d"
                                   % (len(row), len(header)))
        for column in COLUMNS:
            cell = row[index[column]].strip()
            try:
                value = float(cell)
            except ValueError:
                raise CalibrationError(path, line, column, "%r is not a number" % cell)
            if not math.isfinite(value):
                raise CalibrationError(path, line, column, "%r is not a finite number" % cell)
            if column != "lateral_mm" and value < 0:
                raise CalibrationError(path, line, column, "negative value %r" % cell)
            values[column].append(value)
    if not values["cps"]:
        raise CalibrationError(path, 2, None, "no data rows after the header")
    return CalibrationData(values["distance_mm"], values["lateral_mm"], values["cps"])


def write_calibration_csv(path, data):
    with open(path, "w", newline="") as stream:
        writer = csv.writer(stream)
        writer.writerow(COLUMNS)
        for row in zip(data.distance_mm, data.lateral_mm, data.cps):
            writer.writerow(["%.6g" % v for v in row])


def paper_protocol_positions():
    """The paper's calibration grid: (height mm, lateral mm) for 40 positions.

    Heights 5-45 mm by 5 mm with lateral offsets 0-15 mm by 5 mm (36), plus heights 1-4 mm on
    the axis (the paper's 1-5 mm vertical run; 5 mm on axis is already in the grid).
    """
    grid = [(h, x) for h in range(5, 50, 5) for x in range(0, 20, 5)]
    near = [(h, 0) for h in range(1, 5)]
    points = np.array(near + grid, dtype=float)
    return points[:, 0], points[:, 1]


def make_synthetic_calibration(params=None, rng=None, samples_per_point=10, noise=None):
    """Simulate the paper's calibration: mean of ``samples_per_point`` noisy readings per position.

    ``noise`` defaults to Poisson counting with a 1 s reading (our guess at the paper's readout).
    """
    params = ProbeParams() if params is None else params
    if not isinstance(rng, np.random.Generator):
        raise TypeError("make_synthetic_calibration needs a seeded numpy.random.Generator")
    if isinstance(samples_per_point, bool) or not isinstance(samples_per_point, int) or samples_per_point < 1:
        raise ValueError("samples_per_point must be an integer >= 1, got %r" % (samples_per_point,))
    noise = NoiseModel("poisson", dwell_s=1.0) if noise is None else noise
    heights, laterals = paper_protocol_positions()
    rate = expected_cps_dist_angle(*calibration_geometry(heights, laterals), params=params)
    samples, _ = noise.sample(np.repeat(rate[:, None], samples_per_point, axis=1), rng)
    return CalibrationData(heights, laterals, samples.mean(axis=1))


class FitResult:
    """A fitted ProbeParams with the fit's quality on the data it was fitted to."""

    def __init__(self, params, fitted, predicted, measured, success, message, stderr):
        self.params = params
        self.fitted = fitted  # names of the fitted fields
        self.predicted = predicted
        self.measured = measured
        residual = predicted - measured
        self.rmse = float(np.sqrt(np.mean(residual ** 2)))
        total = float(np.sum((measured - measured.mean()) ** 2))
        self.r2 = 1.0 - float(np.sum(residual ** 2)) / total if total > 0 else float("nan")
        self.success = success
        self.message = message
        self.stderr = stderr  # name -> standard error (from the Jacobian), nan if not defined

    def summary(self):
        lines = ["fitted %d positions" % len(self.measured)]
        for name in ("l_mm", "c1", "c2", "r_mm"):
            value = getattr(self.params, name)
            if name in self.fitted:
                lines.append("  %-5s = %10.4f  (+- %.4f)" % (name, value, self.stderr[name]))
            else:
                lines.append("  %-5s = %10.4f  (held)" % (name, value))
        lines.append("  RMSE  = %10.4f cps" % self.rmse)
        lines.append("  R^2   = %10.4f" % self.r2)
        return "\n".join(lines)


def fit_probe_model(data, initial=None, fit_r=False):
    """Least-squares fit of l, C1, C2 (and r) to ``data`` (a CalibrationData); returns FitResult.

    The other fields of ``initial`` (default ProbeParams()) are held; activity and background
    scales must be 1 so that C1 and C2 absorb the calibration source's strength.
    """
    initial = ProbeParams() if initial is None else initial
    names = ["l_mm", "c1", "c2"] + (["r_mm"] if fit_r else [])
    if len(data) <= len(names):
        raise ValueError("fitting %d parameters needs more than %d positions, got %d"
                         % (len(names), len(names), len(data)))
    d_mm, alpha = data.geometry()
    measured = data.cps
    # Work on log-parameters for the positive ones so the optimiser cannot step outside.
    start = np.array([getattr(initial, n) for n in names], dtype=float)
    start[names.index("c2")] = max(start[names.index("c2")], 1e-6)
    x0 = np.log(start)

    def model(logp):
        p = initial.replace(**dict(zip(names, np.exp(logp).tolist())))
        return expected_cps_dist_angle(d_mm, alpha, p, validate=False)

    solution = least_squares(lambda logp: model(logp) - measured, x0, method="trf", x_scale="jac")
    values = np.exp(solution.x)
    params = initial.replace(**dict(zip(names, values.tolist())))
    stderr = _standard_errors(solution, values, names, len(measured))
    return FitResult(params, names, model(solution.x), measured, bool(solution.success), solution.message, stderr)


def fit_probe_counts(d_mm, alpha_rad, counts, dwell_s, initial=None, fit_r=False):
    """Maximum-likelihood fit of l, C1, C2 (and r) to raw counts: the robot's calibration.

    Position i was read for ``dwell_s[i]`` seconds and gave ``counts[i]`` counts, Poisson with
    mean dwell_i * rate(d_i, alpha_i). Least squares on the Poisson deviance residuals
    sign(k - m) sqrt(2 (k log(k / m) - (k - m))) minimises the exact negative log-likelihood, so
    positions with few counts weigh what their counting statistics allow (a least-squares fit of
    rates would weigh them like the bright ones). Returns a ``FitResult`` whose ``measured`` and
    ``predicted`` are rates (cps) and whose ``stderr`` comes from the Fisher information.
    """
    initial = ProbeParams() if initial is None else initial
    d_mm, alpha = np.asarray(d_mm, dtype=float), np.asarray(alpha_rad, dtype=float)
    counts, dwell = np.asarray(counts, dtype=float), np.asarray(dwell_s, dtype=float)
    if not (d_mm.shape == alpha.shape == counts.shape == dwell.shape) or counts.ndim != 1:
        raise ValueError("fit_probe_counts: d_mm, alpha_rad, counts and dwell_s must be 1-D and of equal length")
    if np.any(counts < 0) or np.any(dwell <= 0) or not np.all(np.isfinite(np.concatenate([d_mm, alpha, counts, dwell]))):
        raise ValueError("fit_probe_counts: counts must be >= 0 and dwell times > 0, all finite")
    names = ["l_mm", "c1", "c2"] + (["r_mm"] if fit_r else [])
    if len(counts) <= len(names):
        raise ValueError("fitting %d parameters needs more than %d positions, got %d"
                         % (len(names), len(names), len(counts)))
    start = np.array([getattr(initial, n) for n in names], dtype=float)
    start[names.index("c2")] = max(start[names.index("c2")], 1e-6)

    def rate(logp):
        p = initial.replace(**dict(zip(names, np.exp(logp).tolist())))
        return expected_cps_dist_angle(d_mm, alpha, p, validate=False)

    def deviance_residuals(logp):
        mean = np.maximum(dwell * rate(logp), 1e-300)
        with np.errstate(divide="ignore", invalid="ignore"):
            term = np.where(counts > 0, counts * np.log(counts / mean), 0.0) - (counts - mean)
        return np.sign(counts - mean) * np.sqrt(np.maximum(2.0 * term, 0.0))

    solution = least_squares(deviance_residuals, np.log(start), method="trf", x_scale="jac")
    values = np.exp(solution.x)
    params = initial.replace(**dict(zip(names, values.tolist())))
    predicted = rate(solution.x)
    # Fisher information of the log-parameters: sum_i dwell_i (d rate_i / d theta)^2 / rate_i.
    step = 1e-6
    grads = np.stack([(rate(solution.x + step * e) - rate(solution.x - step * e)) / (2 * step)
                      for e in np.eye(len(names))], axis=1)
    info = (grads * (dwell / np.maximum(predicted, 1e-300))[:, None]).T @ grads
    try:
        stderr = values * np.sqrt(np.clip(np.diag(np.linalg.inv(info)), 0.0, None))
    except np.linalg.LinAlgError:
        stderr = np.full(len(names), np.nan)
    return FitResult(params, names, predicted, counts / dwell, bool(solution.success), solution.message,
                     dict(zip(names, stderr.tolist())))


def _standard_errors(solution, values, names, n):
    """Standard errors from J^T J (in the log-parameters, mapped back by the chain rule)."""
    dof = n - len(names)
    sigma2 = 2.0 * solution.cost / dof
    try:
        cov = np.linalg.inv(solution.jac.T @ solution.jac) * sigma2
        err = values * np.sqrt(np.clip(np.diag(cov), 0.0, None))
    except np.linalg.LinAlgError:
        err = np.full(len(names), np.nan)
    return dict(zip(names, err.tolist()))


def plot_fit(result, path, title=None):
    """Write a PNG of measured against predicted CPS (matplotlib, Agg backend)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5, 5))
    ax.scatter(result.measured, result.predicted, s=18, label="positions")
    top = 1.05 * max(result.measured.max(), result.predicted.max())
    ax.plot([0, top], [0, top], "k--", lw=1, label="predicted = measured")
    ax.set_xlim(0, top)
    ax.set_ylim(0, top)
    ax.set_xlabel("measured CPS")
    ax.set_ylabel("predicted CPS")
    p = result.params
    ax.set_title(title or "l=%.2f mm, C1=%.2f, C2=%.3f, r=%.2f mm\nRMSE %.2f cps, R^2 %.3f"
                 % (p.l_mm, p.c1, p.c2, p.r_mm, result.rmse, result.r2), fontsize=9)
    ax.legend(loc="upper left", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def main(argv=None):
    """Command line of scripts/fit_probe_model.py; returns the exit status."""
    parser = argparse.ArgumentParser(description="Fit the Corrected Solid Angle Model (l, C1, C2, "
                                     "optionally r) to a calibration CSV with header "
                                     "distance_mm,lateral_mm,cps.")
    parser.add_argument("csv", help="calibration measurements")
    parser.add_argument("--fit-r", action="store_true", help="also fit the effective radius r")
    parser.add_argument("--r-mm", type=float, default=None, help="r to hold (or to start from with --fit-r)")
    parser.add_argument("--config", default=None, help="probe config giving the start values (default config/probe.yaml)")
    parser.add_argument("--plot", metavar="FILE", default=None, help="write a PNG of measured vs predicted CPS")
    args = parser.parse_args(argv)
    try:
        initial = ProbeParams.from_config(args.config).replace(activity_scale=1.0, background_scale=1.0)
        if args.r_mm is not None:
            initial = initial.replace(r_mm=args.r_mm)
        data = read_calibration_csv(args.csv)
        result = fit_probe_model(data, initial, fit_r=args.fit_r)
    except (CalibrationError, ConfigError, ProbeModelError, ValueError) as exc:
        sys.stderr.write("error: %s\n" % exc)
        return 2
    print(result.summary())
    if not result.success:
        print("warning: the optimiser did not converge: %s" % result.message)
    if args.plot:
        plot_fit(result, args.plot)
        print("plot written to %s" % args.plot)
    return 0
