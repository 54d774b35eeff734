#!/usr/bin/env python3
"""A participant that joins the lockstep and then holds the clock on the wall clock for ever (a
bug: a wait on something that needs simulated time). For rostest_lockstep_clock.py, which checks
that the clock drops it, and drops it at once when its process is killed."""
import time

import rospy

from dvrk_radioguide.ros import lockstep

if __name__ == "__main__":
    rospy.init_node("lockstep_participant", anonymous=True)
    if not lockstep.join().active:
        raise SystemExit("lockstep_participant: no lockstep clock")
    while not rospy.is_shutdown():
        time.sleep(0.1)
