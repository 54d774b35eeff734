"""report.png of a run record (matplotlib, Agg backend: no display needed).

Panels: the probe-tip path (top view x-y and side view x-z, mm, PSM base frame) with the start,
the end and the estimated source; the CPS raw and Kalman-filtered against the step with the
Phase I / Phase II boundary; the Phase I scan grids (one per round, blurred values, peak marked);
where the record has them (the Bayesian modes, a probe that gives counts), the posterior's 95 %
radius against the step and the counts of each reading.
"""
import math
import warnings

import numpy as np


def _phase_boundary(phase):
    """Index of the first Phase II step (None when there is none)."""
    idx = np.nonzero(np.asarray(phase) == 1)[0]
    return int(idx[0]) if idx.size else None


def write_report(path, steps, rounds=None, summary=None):
    """Write the figure to ``path``. ``steps``: {column: array} of run_record.STEP_COLUMNS;
    ``rounds``: Scanner.rounds(0) dicts (may be empty); ``summary``: the summary dict."""
    import matplotlib  # only a run that writes its report needs matplotlib (heavy; the summary does not)

    matplotlib.use("Agg")
    with warnings.catch_warnings():  # a mixed system/pip matplotlib warns about Axes3D, unused here
        warnings.simplefilter("ignore")
        import matplotlib.pyplot as plt

    rounds = list(rounds or [])
    summary = summary or {}
    n_grid = min(len(rounds), 6)
    r95 = np.asarray(steps.get("posterior_r95_mm", []), dtype=float)
    counts = np.asarray(steps.get("counts", []), dtype=float)
    bayes_row = bool(np.isfinite(r95).any() or np.isfinite(counts).any())
    ratios = [1.3] + ([1.0] if n_grid else []) + ([0.9] if bayes_row else [])
    rows = len(ratios)
    fig = plt.figure(figsize=(13, 3.0 + 2.7 * rows))
    grid = fig.add_gridspec(rows, 6, height_ratios=ratios)
    ax_xy = fig.add_subplot(grid[0, 0:2])
    ax_xz = fig.add_subplot(grid[0, 2:4])
    ax_cps = fig.add_subplot(grid[0, 4:6])

    tip = np.stack([steps.get("tip_x", []), steps.get("tip_y", []), steps.get("tip_z", [])], -1) * 1e3 \
        if len(steps.get("tip_x", [])) else np.zeros((0, 3))
    est = summary.get("estimated_target")
    for ax, (i, j), name in ((ax_xy, (0, 1), "top view"), (ax_xz, (0, 2), "side view")):
        if len(tip):
            ax.plot(tip[:, i], tip[:, j], "-", color="0.3", lw=1.0, label="tip path")
            ax.plot(tip[0, i], tip[0, j], "o", color="tab:blue", label="first step")
            ax.plot(tip[-1, i], tip[-1, j], "s", color="tab:green", label="end")
        if est is not None:
            ax.plot(est[i] * 1e3, est[j] * 1e3, "*", color="tab:red", ms=12, label="estimated source")
        ax.set_xlabel("%s (mm)" % "xyz"[i])
        ax.set_ylabel("%s (mm)" % "xyz"[j])
        ax.set_title("probe tip, %s (%s)" % (name, summary.get("frame_id", "base frame")))
        ax.set_aspect("equal", adjustable="datalim")
        ax.grid(True, alpha=0.3)
    ax_xy.legend(fontsize=7, loc="best")

    step = steps.get("step", np.zeros(0))
    if len(step):
        ax_cps.plot(step, steps["cps_raw"], ".", ms=3, color="tab:orange", label="raw")
        ax_cps.plot(step, steps["cps_filtered"], "-", lw=1.2, color="tab:blue", label="Kalman filtered")
        b = _phase_boundary(steps.get("phase", []))
        if b is not None and b > 0:  # (a run that is all Phase II has no boundary to show)
            ax_cps.axvline(step[b] - 0.5, color="k", ls="--", lw=1, label="phase I | phase II")
    ax_cps.set_xlabel("step")
    ax_cps.set_ylabel("CPS")
    ax_cps.set_title("probe reading")
    ax_cps.grid(True, alpha=0.3)
    ax_cps.legend(fontsize=7, loc="best")

    for k in range(n_grid):
        r = rounds[k]
        ax = fig.add_subplot(grid[1, k])
        values = np.asarray(r["blurred"], dtype=float)
        extent_deg = math.degrees(r["alpha"])
        image = ax.imshow(values, origin="lower", cmap="inferno",
                          extent=[-extent_deg, extent_deg, -extent_deg, extent_deg])
        g = values.shape[0]
        pi, pj = r["peak"]
        cell = 2 * extent_deg / max(g - 1, 1)
        ax.plot(-extent_deg + pj * cell, -extent_deg + pi * cell, "c+", ms=10, mew=2)
        ax.set_title("round %d, alpha %.0f deg" % (k + 1, extent_deg), fontsize=8)
        ax.set_xlabel("yaw (deg)", fontsize=7)
        ax.set_ylabel("pitch (deg)", fontsize=7)
        ax.tick_params(labelsize=6)
        fig.colorbar(image, ax=ax, fraction=0.046, pad=0.04).ax.tick_params(labelsize=6)

    if bayes_row:
        step_all = np.asarray(steps.get("step", np.arange(len(r95))), dtype=float)
        ax_r = fig.add_subplot(grid[rows - 1, 0:3])
        ok = np.isfinite(r95) & (r95 > 0)  # (a log scale: a radius of 0 has no place on it)
        if ok.any():
            ax_r.semilogy(step_all[ok], r95[ok], "-", color="tab:purple", lw=1.2)
            ax_r.axhline(5.0, color="0.6", ls=":", lw=1, label="5 mm")
            ax_r.legend(fontsize=7, loc="best")
        ax_r.set_xlabel("step")
        ax_r.set_ylabel("95 % radius (mm)")
        ax_r.set_title("posterior over the source: 95 % radius")
        ax_r.grid(True, alpha=0.3)
        ax_k = fig.add_subplot(grid[rows - 1, 3:6])
        ok = np.isfinite(counts)
        if ok.any():
            ax_k.vlines(step_all[ok], 0.0, counts[ok], color="tab:orange", lw=0.8)
            ax_k.set_ylim(0.0, max(1.0, float(np.nanmax(counts))) * 1.05)  # (all zeros: still a scale)
            ax_k.set_title("counts per reading (%d in all)" % int(np.nansum(counts)))
        else:
            ax_k.set_title("counts per reading (the probe gave none)")
        ax_k.set_xlabel("step")
        ax_k.set_ylabel("counts")
        ax_k.grid(True, alpha=0.3)

    title = "mode %s: %s" % (summary.get("mode", "?"), summary.get("outcome", "?"))
    if summary.get("abort_reason"):
        title += " (%s)" % summary["abort_reason"]
    title += "; phase I %s, phase II %s steps" % (summary.get("phase1_steps", "?"), summary.get("phase2_steps", "?"))
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path
