"""Where the sources a cell found and missed lie: success split by the source's place.

A cell's success rate hides where its misses are. This reads the per-episode CSVs that
``evaluate.py`` writes (one or more output folders of one cell, e.g. its seeds) and splits the
runs by three coordinates of the source, all from the episodes' own geometry
(config/episodes.yaml, the start pose's forward kinematics):

- ``depth``: how far the source lies in front of the start detector face, along the start axis
  (mm; the episodes keep every source at least ``min_depth_mm`` deep). The wrist cannot turn the
  probe back up at a shallow source beside the tip, so this is where the arm's reach shows;
- ``off``: the source's distance from the nominal target, the centre of the episodes' spread
  and of the node's prior (mm). How far into the prior's tail the search had to go;
- ``azimuth``: the angle about the start axis between the source and the nominal target
  (deg, 0-180): on the nominal's side of the start axis or across it.

For each bin: the runs, those found by the probe time asked (the tip first within the success
radius by then, as the anytime tables count) and that share with its 95 % Wilson interval.
"""
import argparse
import csv
import glob
import json
import math
import os
import sys

import numpy as np

from . import episodes as episodes_mod
from .evaluation import anytime_of_hits, wilson_interval
from .simulator import CONTROL_PERIOD_S

#: bin edges per coordinate (the last bin is open)
DEFAULT_EDGES = {
    "depth": (0.0, 20.0, 40.0, 70.0),
    "off": (0.0, 40.0, 70.0, 100.0),
    "azimuth": (0.0, 45.0, 90.0, 135.0),
}
UNITS = {"depth": "mm", "off": "mm", "azimuth": "deg"}
#: what makes two result folders the same cell (their seeds may differ)
CELL_KEYS = ("mode", "sigma_mm", "noise", "activity_scale", "background_scale", "prior_sigma_mm",
             "prior_sigma_scales", "time_budget_s", "dwell_s", "r_mm", "radius_mm")


class WhereFoundError(ValueError):
    pass


def load_cell(dirs):
    """The episodes of one cell pooled over output folders ``dirs`` of ``evaluate.py``.

    Returns (cell, targets (n, 3) m, hit times (n,) s: inf where the run never succeeded).
    Each folder must hold exactly one cell (one row in results.json and its episodes CSV), and
    all folders the same cell: pooling different cells would mix what the split is meant to
    tell apart."""
    if not dirs:
        raise WhereFoundError("no result folders given")
    cell, targets, hits = None, [], []
    for d in dirs:
        path = os.path.join(d, "results.json")
        if not os.path.isfile(path):
            raise WhereFoundError("%s: no results.json (is it an output folder of evaluate.py?)" % d)
        with open(path) as stream:
            rows = json.load(stream)
        if not isinstance(rows, list) or len(rows) != 1:
            raise WhereFoundError("%s: results.json holds %s cells; give folders of one cell each"
                                  % (d, len(rows) if isinstance(rows, list) else "no list of"))
        row = rows[0]
        this = {k: row.get(k) for k in CELL_KEYS}
        if cell is None:
            cell = this
        elif this != cell:
            diff = sorted(k for k in CELL_KEYS if this[k] != cell[k])
            raise WhereFoundError("%s is another cell than %s (%s differ)" % (d, dirs[0], ", ".join(diff)))
        files = glob.glob(os.path.join(d, "episodes_%s_sigma*.csv" % row["mode"]))
        if len(files) != 1:
            raise WhereFoundError("%s: expected one episodes_%s_sigma*.csv, found %d" % (d, row["mode"], len(files)))
        n_before = len(targets)
        with open(files[0]) as stream:
            for rec in csv.DictReader(stream):
                targets.append([float(rec["target_x"]), float(rec["target_y"]), float(rec["target_z"])])
                steps = int(rec["hit_phase1"]) + int(rec["hit_phase2"])
                hits.append(steps * CONTROL_PERIOD_S if rec["success"] == "1" else math.inf)
        runs = len(targets) - n_before
        if runs != int(row["runs"]):
            raise WhereFoundError("%s: the episodes CSV has %d runs, results.json %d" % (d, runs, row["runs"]))
        # the hit times read here must give the folder's own anytime figures, or the split would
        # not describe what was scored
        scored = row.get("success_by_s") or {}
        mine = anytime_of_hits(hits[n_before:], sorted(float(t) for t in scored))["success_by_s"]
        for limit in sorted(scored, key=float):
            found, expected = int(round(mine["%g" % float(limit)] * runs)), int(round(scored[limit] * runs))
            if found != expected:
                raise WhereFoundError("%s: the episodes CSV finds %d by %s s, results.json %d"
                                      % (d, found, limit, expected))
    return cell, np.asarray(targets, dtype=float), np.asarray(hits, dtype=float)


def coordinates(setup, targets_m):
    """depth, off and azimuth (each (n,)) of sources ``targets_m`` (n, 3) m, PSM base frame: see
    the module docstring."""
    pose = setup.start_pose()
    tip, axis = pose[:3, 3], pose[:3, 2]
    rel = 1e3 * (np.asarray(targets_m, dtype=float) - tip)
    depth = rel @ axis
    nominal = 1e3 * (setup.nominal_target() - tip)
    off = np.linalg.norm(rel - nominal, axis=1)
    side = rel - np.outer(depth, axis)
    ref = nominal - (nominal @ axis) * axis
    norms = np.linalg.norm(side, axis=1) * np.linalg.norm(ref)
    cos = np.where(norms > 1e-9, side @ ref / np.maximum(norms, 1e-300), 1.0)
    azimuth = np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))
    return {"depth": depth, "off": off, "azimuth": azimuth}


def split(values, hits, edges, by_s):
    """Rows per bin of ``values``: the bin's range, runs, found by ``by_s`` and that share's 95 %
    Wilson interval (None for an empty bin)."""
    rows = []
    bounds = list(edges) + [math.inf]
    for lo, hi in zip(bounds[:-1], bounds[1:]):
        inside = (values >= lo) & (values < hi)
        n = int(inside.sum())
        k = int((hits[inside] <= by_s + 1e-9).sum())
        rows.append({"low": lo, "high": hi, "runs": n, "found": k,
                     "share": k / float(n) if n else None, "ci": list(wilson_interval(k, n)) if n else None})
    return rows


def where_found(dirs, by_s=300.0, edges=None, setup=None):
    """The split of the cell in ``dirs`` by each coordinate: a dict with the cell, the runs, the
    found by ``by_s`` and per coordinate its rows (``split``)."""
    cell, targets, hits = load_cell(dirs)
    budget = cell.get("time_budget_s")
    if budget is not None and by_s > budget + 1e-9:
        raise WhereFoundError("--by-s %g is past the cell's time budget of %g s" % (by_s, budget))
    setup = episodes_mod.EpisodeSetup.from_config() if setup is None else setup
    coords = coordinates(setup, targets)
    edges = dict(DEFAULT_EDGES, **(edges or {}))
    return {"cell": cell, "folders": len(dirs), "runs": int(len(hits)), "by_s": by_s,
            "found": int((hits <= by_s + 1e-9).sum()),
            "splits": {name: split(coords[name], hits, edges[name], by_s) for name in DEFAULT_EDGES}}


def _range(row, unit):
    hi = "" if math.isinf(row["high"]) else "%g" % row["high"]
    return "%g-%s %s" % (row["low"], hi, unit) if hi else "%g %s and more" % (row["low"], unit)


def format_report(report):
    """Markdown: one table per coordinate."""
    c = report["cell"]
    lines = ["%s, %s noise, activity %g, sigma %g mm: %d of %d runs found by %g s (%d folders)" % (
        c["mode"], c["noise"], c["activity_scale"], c["sigma_mm"], report["found"], report["runs"],
        report["by_s"], report["folders"])]
    for name, rows in report["splits"].items():
        lines += ["", "| %s | runs | found by %g s | share [95 %%] |" % (name, report["by_s"]), "|---|---|---|---|"]
        for row in rows:
            share = "-" if row["share"] is None else "%.2f [%.2f, %.2f]" % (row["share"], row["ci"][0], row["ci"][1])
            lines.append("| %s | %d | %d | %s |" % (_range(row, UNITS[name]), row["runs"], row["found"], share))
    return "\n".join(lines)


def _edges(text):
    try:
        values = [float(v) for v in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError("bin edges are comma-separated numbers, got %r" % text)
    if not values or any(b <= a for a, b in zip(values, values[1:])) or not all(map(math.isfinite, values)):
        raise argparse.ArgumentTypeError("bin edges must be finite and increasing, got %r" % text)
    return tuple(values)


def build_parser():
    p = argparse.ArgumentParser(description="Where the sources of one evaluate.py cell were found and missed: "
                                "success by the source's depth in front of the start face, distance from the "
                                "nominal target, and azimuth about the start axis.")
    p.add_argument("dirs", nargs="+", help="output folders of evaluate.py of one cell (e.g. its seeds)")
    p.add_argument("--by-s", type=float, default=300.0, help="count a run found if it was by this probe time (s)")
    for name in DEFAULT_EDGES:
        p.add_argument("--%s-edges" % name, type=_edges, default=None,
                       help="bin edges of %s (%s, comma-separated; default %s)"
                       % (name, UNITS[name], ",".join("%g" % v for v in DEFAULT_EDGES[name])))
    p.add_argument("--json", action="store_true", help="print the report as JSON")
    return p


def main(argv=None, print_fn=print):
    parser = build_parser()
    args = parser.parse_args(argv)
    if not (args.by_s > 0 and math.isfinite(args.by_s)):
        parser.error("--by-s must be a positive number of seconds")
    edges = {name: getattr(args, "%s_edges" % name) for name in DEFAULT_EDGES
             if getattr(args, "%s_edges" % name) is not None}
    try:
        report = where_found(args.dirs, args.by_s, edges)
    except WhereFoundError as exc:
        parser.error(str(exc))
    print_fn(json.dumps(report) if args.json else format_report(report))
    return 0


if __name__ == "__main__":
    sys.exit(main())
