#!/usr/bin/env python3
"""`make demo`: demo.launch headless, then the run's summary; exit 0 when localised (dvrk_radioguide.ros.demo_runner)."""
import sys

from dvrk_radioguide.ros.demo_runner import main

if __name__ == "__main__":
    sys.exit(main())
