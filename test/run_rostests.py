#!/usr/bin/env python3
"""Run every test/*.test with rostest and fail when any of them fails.

rostest's exit status is checked (never `--text`, which hides failures), and the counts come
from its summary, so a launch file whose test nodes ran nothing is a failure too. Each test's
full output goes to build/test_results/<name>.log; the last line is `N passed, N failed`.

The tests on the lockstep clock (their launch file sets the bench's ``lockstep`` to true) give
the same results however loaded the machine, so they run ``--jobs`` at a time (default 2, or
$ROSTEST_JOBS), each on a master of its own, the longest first; the wall-clock ones (about the
machine, or about wall-time behaviour) run after them, one at a time. ``--clock lockstep`` or
``--clock wall`` runs only those (make test runs the lockstep ones beside pytest, the wall-clock
ones alone afterwards).
Usage: run_rostests.py [--jobs N] [--clock lockstep|wall] [NAME ...]   (names without .test; default: all)
"""
import argparse
import glob
import os
import re
import subprocess
import sys
import threading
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


def on_lockstep(path):
    """Whether the launch file runs its bench on the lockstep clock."""
    with open(path) as f:
        return re.search(r'<arg\s+name="lockstep"\s+value="true"\s*/>', f.read()) is not None


def run_one(path, env):
    """(name, ok, tests, failed, seconds, output) of one launch file."""
    name = os.path.splitext(os.path.basename(path))[0]
    start = time.time()
    proc = subprocess.run(
        ["rostest", "--results-base-dir", RESULTS, "dvrk_radioguide", os.path.basename(path)],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, env=env, universal_newlines=True,
    )
    with open(os.path.join(RESULTS, name + ".log"), "w") as out:
        out.write(proc.stdout)
    counts = summary_counts(proc.stdout)
    ok = proc.returncode == 0 and counts is not None and counts[0] > 0 and counts[1] == counts[2] == 0
    ntests = counts[0] if counts else 0
    bad = 0 if ok else max((counts[1] + counts[2]) if counts else 1, 1)
    return name, ok, ntests, bad, time.time() - start, proc.stdout


#: The longest lockstep tests, started first so that two jobs end close together.
LONGEST_FIRST = ("localize_modes", "fault_injection")


def _name(path):
    return os.path.splitext(os.path.basename(path))[0]


def main(argv):
    parser = argparse.ArgumentParser(description="Run the rostests (test/*.test).")
    parser.add_argument("--jobs", type=int, default=int(os.environ.get("ROSTEST_JOBS", "2")),
                        help="lockstep tests at a time")
    parser.add_argument("--clock", choices=("lockstep", "wall"), help="only the tests on this clock")
    parser.add_argument("names", nargs="*", help="tests to run (names without .test; default: all)")
    args = parser.parse_args(argv)
    jobs = args.jobs
    files = sorted(glob.glob(os.path.join(HERE, "*.test")))
    if args.names:
        files = [f for f in files if _name(f) in args.names]
    if args.clock:
        files = [f for f in files if on_lockstep(f) == (args.clock == "lockstep")]
    if not files:
        print("no rostest files found")
        return 1
    os.makedirs(RESULTS, exist_ok=True)
    env = dict(os.environ)
    env.setdefault("ROS_HOSTNAME", "localhost")
    env.pop("ROS_IP", None)
    totals = {"passed": 0, "failed": 0}
    lock = threading.Lock()

    def report(result):
        name, ok, ntests, bad, seconds, output = result
        with lock:
            totals["passed"] += ntests - min(bad, ntests) if not ok else ntests
            totals["failed"] += bad
            print("%-40s %s  (%s tests, %.1f s, log %s)" % (
                name, "ok" if ok else "FAILED", ntests, seconds,
                os.path.relpath(os.path.join(RESULTS, name + ".log"), ROOT)), flush=True)
            if not ok:
                print("\n".join("    " + line for line in output.splitlines()[-30:]), flush=True)

    lockstep_files = sorted((f for f in files if on_lockstep(f)),
                            key=lambda f: (LONGEST_FIRST.index(_name(f)) if _name(f) in LONGEST_FIRST
                                           else len(LONGEST_FIRST), _name(f)))
    queue = list(lockstep_files)

    def worker():
        while True:
            with lock:
                if not queue:
                    return
                path = queue.pop(0)
            report(run_one(path, env))

    threads = [threading.Thread(target=worker) for _ in range(max(1, min(jobs, len(queue))))]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    for path in files:
        if path not in lockstep_files:
            report(run_one(path, env))
    print("rostest: %d passed, %d failed" % (totals["passed"], totals["failed"]))
    return 0 if totals["failed"] == 0 else 1


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
