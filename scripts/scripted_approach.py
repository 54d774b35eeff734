#!/usr/bin/env python3
"""Bench demo: scripted approach of the probe to a known target (see dvrk_radioguide.ros.scripted_approach_node)."""
from dvrk_radioguide.ros.scripted_approach_node import main

if __name__ == "__main__":
    main()
