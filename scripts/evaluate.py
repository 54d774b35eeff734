#!/usr/bin/env python3
"""Evaluate localisation modes in the batched simulator (the paper's protocol); see docs/episodes.md."""
import sys

from dvrk_radioguide.sim.evaluation import main

if __name__ == "__main__":
    main()
    sys.exit(0)
