#!/usr/bin/env python3
"""Simulated /clock faster than real time (see dvrk_radioguide.ros.sim_clock_node)."""
from dvrk_radioguide.ros.sim_clock_node import main

if __name__ == "__main__":
    main()
