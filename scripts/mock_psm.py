#!/usr/bin/env python3
"""Mock dVRK 2.2 PSM over the CRTK topics (see dvrk_radioguide.ros.mock_psm_node)."""
from dvrk_radioguide.ros.mock_psm_node import main

if __name__ == "__main__":
    main()
