#!/usr/bin/env python3
"""Simulated gamma probe: publishes CPS for the PSM's probe pose (see dvrk_radioguide.ros.probe_sim_node)."""
from dvrk_radioguide.ros.probe_sim_node import main

if __name__ == "__main__":
    main()
