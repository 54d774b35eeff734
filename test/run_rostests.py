#!/usr/bin/env python3
"""Run every test/*.test with rostest and fail when any of them fails.

rostest's exit status is checked (never `--text`, which hides failures), and the counts come
from its summary, so a launch file whose test nodes ran nothing is a failure too. Each test's
full output goes to build/test_results/<name>.log; the last line is `N passed, N failed`.
Usage: run_rostests.py [NAME ...]   (names without .test; default: all)
"""
import glob
import os
import re
import subprocess
import sys
import time

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
RESULTS = os.path.join(ROOT, "build", "test_results")


def summary_counts(output):
    """(tests, errors, failures) from rostest's SUMMARY block, or None if it has none."""
    tests = re.search(r"\* TESTS: (\d+)", output)
    errors = re.search(r"\* ERRORS: (\d+)", output)
    failures = re.search(r"\* FAILURES: (\d+)", output)
    if not (tests and errors and failures):
        return None
    return int(tests.group(1)), int(errors.group(1)), int(failures.group(1))


def main(argv):
    files = sorted(glob.glob(os.path.join(HERE, "*.test")))
    if argv:
        files = [f for f in files if os.path.splitext(os.path.basename(f))[0] in argv]
    if not files:
        print("no rostest files found")
        return 1
    os.makedirs(RESULTS, exist_ok=True)
    env = dict(os.environ)
    env.setdefault("ROS_HOSTNAME", "localhost")
    env.pop("ROS_IP", None)
    passed = failed = 0
    for path in files:
        name = os.path.splitext(os.path.basename(path))[0]
        log = os.path.join(RESULTS, name + ".log")
        start = time.time()
        proc = subprocess.run(
            ["rostest", "--results-base-dir", RESULTS, "dvrk_radioguide", os.path.basename(path)],
            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, env=env, universal_newlines=True,
        )
        with open(log, "w") as out:
            out.write(proc.stdout)
        counts = summary_counts(proc.stdout)
        ok = proc.returncode == 0 and counts is not None and counts[0] > 0 and counts[1] == counts[2] == 0
        ntests = counts[0] if counts else 0
        if ok:
            passed += ntests
        else:
            bad = (counts[1] + counts[2]) if counts else 1
            failed += max(bad, 1)
            passed += max(ntests - bad, 0)
        print("%-40s %s  (%s tests, %.1f s, log %s)" % (
            name, "ok" if ok else "FAILED", ntests, time.time() - start, os.path.relpath(log, ROOT)))
        if not ok:
            print("\n".join("    " + line for line in proc.stdout.splitlines()[-30:]))
    print("rostest: %d passed, %d failed" % (passed, failed))
    return 0 if failed == 0 else 1


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
