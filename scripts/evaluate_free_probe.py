#!/usr/bin/env python3
"""The Bayesian searcher moving a free-flying probe (no arm): what the arm costs the search."""
import sys

from dvrk_radioguide.sim.free_probe import main

if __name__ == "__main__":
    sys.exit(main())
