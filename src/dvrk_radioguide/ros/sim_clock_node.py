"""A simulated clock: publishes ``/clock`` faster (or slower) than real time.

``rosrun dvrk_radioguide sim_clock.py _speed:=3`` with ``/use_sim_time`` true makes every node
of the stack (mock PSM, simulated probe, localisation node) run on simulated time. The clock
paces itself on the wall clock: simulated time advances by ``~step`` seconds per message, at
``speed`` simulated seconds per wall second. It never reads ROS time itself.

Parameters: ``~speed`` (simulated s per wall s, default 1), ``~step`` (simulated s per /clock
message, default 0.005: the 100 Hz loops of the mock and the node see 5 ms resolution, and the clock costs 200 messages per wall second per unit of speed),
``~start`` (the first simulated time, s, default 100; not 0, which rospy takes for "no clock yet").
If the machine cannot keep up, the clock does not run ahead of the wall pacing: it lags and
catches up without skipping simulated time, so each message still advances by ``~step``.
"""
import time

import rospy
from rosgraph_msgs.msg import Clock


class SimClock(object):
    def __init__(self, speed=1.0, step=0.005, start=100.0):
        for name, value in (("~speed", speed), ("~step", step), ("~start", start)):
            if not (isinstance(value, (int, float)) and value > 0):
                raise ValueError("%s must be a number > 0, got %r" % (name, value))
        self.speed, self.step, self.start = float(speed), float(step), float(start)
        self.pub = rospy.Publisher("/clock", Clock, queue_size=10)

    def spin(self):
        wall0 = time.time()
        k = 0
        msg = Clock()
        while not rospy.core.is_shutdown():
            sim = self.start + k * self.step
            msg.clock = rospy.Time.from_sec(sim)
            self.pub.publish(msg)
            k += 1
            delay = wall0 + k * self.step / self.speed - time.time()
            if delay > 0:
                time.sleep(delay)


def main():
    rospy.init_node("sim_clock")
    try:
        node = SimClock(float(rospy.get_param("~speed", 1.0)), float(rospy.get_param("~step", 0.005)),
                        float(rospy.get_param("~start", 100.0)))
    except ValueError as exc:
        rospy.logfatal("sim_clock: %s" % exc)
        raise SystemExit(2)
    rospy.loginfo("sim_clock: /clock at %g x real time, %g s steps", node.speed, node.step)
    node.spin()
