"""``kill -USR1`` on a node prints every thread's stack and the node goes on (``ros.stack_dump``:
how a node that stops answering says where it waits)."""
import os
import signal
import subprocess
import sys
import time

import pytest

import dvrk_radioguide

# A process that installs the dump, then waits in a named function in a second thread.
CHILD = r"""
import sys, threading, time
from dvrk_radioguide.ros.stack_dump import dump_stacks_on_sigusr1
dump_stacks_on_sigusr1()
def waits_in_a_callback():
    time.sleep(30)
threading.Thread(target=waits_in_a_callback, daemon=True).start()
print("ready", flush=True)
time.sleep(3)
print("still running", flush=True)
"""


@pytest.mark.skipif(not hasattr(signal, "SIGUSR1"), reason="POSIX only")
def test_sigusr1_dumps_every_thread_and_the_process_goes_on():
    package = os.path.dirname(os.path.dirname(dvrk_radioguide.__file__))  # wherever this run imports it from
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([package, os.environ.get("PYTHONPATH", "")]))
    proc = subprocess.Popen([sys.executable, "-c", CHILD], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            universal_newlines=True, env=env)
    try:
        assert proc.stdout.readline().strip() == "ready"
        time.sleep(0.2)  # the second thread is in its sleep
        os.kill(proc.pid, signal.SIGUSR1)
        out, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0, err
    assert "still running" in out  # the signal did not end it
    assert "waits_in_a_callback" in err  # the other thread's stack ...
    assert "Current thread 0x" in err and "line 9 in <module>" in err  # ... and the main thread's
