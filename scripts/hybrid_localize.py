#!/usr/bin/env python3
"""Radiotracer localisation on a dVRK PSM (see dvrk_radioguide.ros.localize_node)."""
from dvrk_radioguide.ros.localize_node import main

if __name__ == "__main__":
    main()
