#!/usr/bin/env python3
"""One episode of a Bayesian mode, second by second (dvrk_radioguide.sim.episode_trace)."""
import sys

from dvrk_radioguide.sim.episode_trace import main

if __name__ == "__main__":
    sys.exit(main())
