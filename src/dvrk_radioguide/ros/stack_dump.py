"""``kill -USR1 <pid>`` makes a node print every thread's stack to its stderr, and it goes on.

A node that stops answering (a callback that never returns, a wait that never ends) then says
where it waits, on the robot as on the bench; the rostests ask every node for it when a scenario
times out (test/rostest_helpers.py). POSIX only; elsewhere it does nothing. Plain Python: no ROS.
"""
import faulthandler
import signal


def dump_stacks_on_sigusr1():
    """Install the handler (``faulthandler``: it runs even while a thread holds the GIL in C)."""
    if hasattr(faulthandler, "register") and hasattr(signal, "SIGUSR1"):
        faulthandler.register(signal.SIGUSR1, all_threads=True)
