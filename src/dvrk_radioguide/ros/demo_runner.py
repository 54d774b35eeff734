"""``make demo``: run launch/demo.launch headless, print the summary and the record, exit with the outcome.

roslaunch's own exit status does not carry the node's, so the node's record tells: the run's
folder (the one new folder under ``record_dir`` with a summary.json) is found after roslaunch
returns, its summary printed, and the exit status is 0 only when its outcome is ``localized``.
Arguments are passed to roslaunch unchanged (``make demo ARGS='mode:=scan target:="0 0.02 -0.23"'``);
``auto_confirm:=true`` and the default ``record_dir`` are added unless given.
"""
import os
import subprocess
import sys

from .. import paths
from ..run.operator_console import format_summary
from ..run.run_record import read_summary


def _arg_value(args, name):
    for a in args:
        if a.startswith(name + ":="):
            return a.split(":=", 1)[1]
    return None


def run_folders(base):
    if not os.path.isdir(base):
        return set()
    return {d for d in os.listdir(base) if os.path.isfile(os.path.join(base, d, "summary.json"))}


def main(argv=None, print_fn=print):
    args = list(sys.argv[1:] if argv is None else argv)
    if _arg_value(args, "auto_confirm") is None:
        args.append("auto_confirm:=true")
    base = _arg_value(args, "record_dir")
    if base is None:
        base = paths.record_base()
        args.append("record_dir:=" + base)
    base = os.path.abspath(os.path.expanduser(base))
    before = run_folders(base)
    cmd = ["roslaunch", "dvrk_radioguide", "demo.launch"] + args
    print_fn("[demo] " + " ".join(cmd))
    try:
        status = subprocess.call(cmd)
    except KeyboardInterrupt:
        status = 130
    new = sorted(run_folders(base) - before)
    if len(new) != 1:
        print_fn("[demo] roslaunch exited %d and left %d new run record(s) under %s: no outcome to report"
                 % (status, len(new), base))
        return 1
    folder = os.path.join(base, new[0])
    summary = read_summary(folder)
    print_fn("")
    print_fn(format_summary(summary, folder))
    print_fn("[demo] files: %s" % ", ".join(sorted(os.listdir(folder))))
    code = 0 if summary["outcome"] == "localized" else 1
    print_fn("[demo] %s: exit %d" % ("source localised" if code == 0 else "source NOT localised", code))
    return code
