#!/usr/bin/env python3
"""Where one evaluate.py cell found and missed its sources (dvrk_radioguide.sim.where_found)."""
import sys

from dvrk_radioguide.sim.where_found import main

if __name__ == "__main__":
    sys.exit(main())
