#!/usr/bin/env python3
"""Probe calibration by the robot, the paper's protocol (see dvrk_radioguide.ros.calibrate_node)."""
from dvrk_radioguide.ros.calibrate_node import main

if __name__ == "__main__":
    main()
