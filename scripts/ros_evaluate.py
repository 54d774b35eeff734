#!/usr/bin/env python3
"""The evaluation through the whole ROS stack on simulated time (dvrk_radioguide.ros.ros_evaluate)."""
from dvrk_radioguide.ros.ros_evaluate import script_main

if __name__ == "__main__":
    script_main()
