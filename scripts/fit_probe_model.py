#!/usr/bin/env python3
"""Fit the gamma probe model (l, C1, C2, optionally r) to a calibration CSV.

    fit_probe_model.py calibration.csv [--fit-r] [--r-mm R] [--plot fit.png]

The CSV header is distance_mm,lateral_mm,cps (probe pointing down at the source, height and
horizontal offset in mm). A malformed file is reported with its line and column; exit status 2.
"""
import os
import sys

try:
    from dvrk_radioguide.probe.probe_fit import main
except ImportError:  # run from a checkout without the package on the path
    sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "src"))
    from dvrk_radioguide.probe.probe_fit import main

if __name__ == "__main__":
    sys.exit(main())
