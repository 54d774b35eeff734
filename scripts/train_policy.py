#!/usr/bin/env python3
"""Train the Phase II PPO policy on the batched simulator; see docs/policy.md."""
import sys

from dvrk_radioguide.learning.train import main

if __name__ == "__main__":
    main()
    sys.exit(0)
