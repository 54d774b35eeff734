"""ROS node of the simulated gamma probe (``rosrun dvrk_radioguide gamma_probe_sim.py``).

Subscribes ``/<arm>/measured_cp`` (the jaw-tip pose in the PSM base frame, as the dVRK
publishes it), publishes at ``~rate``:
- ``/gamma_probe/reading`` (``dvrk_radioguide/ProbeReading``): cps, counts and dwell time, the
  input of the localisation node (a driver for a real probe would publish the same);
- ``/gamma_probe/cps`` (``std_msgs/Float64``): the same rate, for rqt_plot;
- ``/gamma_probe/ground_truth/target`` (``geometry_msgs/PointStamped``, latched): the true
  source, for evaluation only. No localisation code may read it.
Parameters: ``~arm`` (PSM1), ``~target`` ([x, y, z] m in the PSM base frame; may be changed
while running), ``~rate`` (10 Hz), ``~noise`` (none|paper|poisson, default from
config/probe.yaml), ``~dwell_s`` (default 1/rate), ``~activity_scale``, ``~background_scale``,
``~seed``, ``~probe_config``, ``~kinematics_config``, ``~max_pose_age`` (0.5 s), and for fault
injection ``~stop_at`` (stop publishing that many seconds after start; < 0: never), or while
running ``stop`` / ``resume`` on ``~fault/inject`` (std_msgs/String), announced on the latched
``~fault/onset`` (JSON ``{"kind", "t"}``, ``t`` the ROS time it took effect).
"""
import json

import numpy as np
import rospy
from geometry_msgs.msg import PointStamped, PoseStamped
from std_msgs.msg import Float64, String

from ..probe.counting_noise import NoiseModel
from ..robot.kinematics import PsmKinematics
from ..probe.probe_model import ProbeParams
from ..probe.simulated_probe import SimulatedProbe
from . import lockstep
from .arm_client import pose_to_matrix
from .stack_dump import dump_stacks_on_sigusr1
from dvrk_radioguide.msg import ProbeReading

READING_TOPIC = "/gamma_probe/reading"
CPS_TOPIC = "/gamma_probe/cps"
GROUND_TRUTH_TOPIC = "/gamma_probe/ground_truth/target"


def parse_target(value):
    """[x, y, z] from a list or a "x y z" / "[x, y, z]" string; ValueError otherwise."""
    if isinstance(value, str):
        value = value.replace("[", " ").replace("]", " ").replace(",", " ").split()
    try:
        target = np.array([float(v) for v in value], dtype=float)
    except (TypeError, ValueError):
        raise ValueError("~target must be three numbers x y z in metres, got %r" % (value,))
    if target.shape != (3,) or not np.all(np.isfinite(target)):
        raise ValueError("~target must be three finite numbers x y z in metres, got %r" % (value,))
    return target


class ProbeSimNode(object):
    def __init__(self):
        self.arm = rospy.get_param("~arm", "PSM1").strip("/")
        self.rate = float(rospy.get_param("~rate", 10.0))
        if not self.rate > 0:
            raise ValueError("~rate must be > 0 Hz")
        noise_cfg = NoiseModel.from_config(rospy.get_param("~probe_config", None))
        noise = NoiseModel(rospy.get_param("~noise", noise_cfg.kind),
                           dwell_s=float(rospy.get_param("~dwell_s", 1.0 / self.rate)),
                           sigma_abs=noise_cfg.sigma_abs, sigma_rel=noise_cfg.sigma_rel)
        params = ProbeParams.from_config(rospy.get_param("~probe_config", None))
        params = params.replace(activity_scale=float(rospy.get_param("~activity_scale", params.activity_scale)),
                                background_scale=float(rospy.get_param("~background_scale", params.background_scale)))
        kin = PsmKinematics.from_config(rospy.get_param("~kinematics_config", None))
        self.seed = int(rospy.get_param("~seed", 0))
        self.probe = SimulatedProbe(kin.probe_transform, params, noise, seed=self.seed)
        self.target = parse_target(rospy.get_param("~target"))
        self.max_pose_age = float(rospy.get_param("~max_pose_age", 0.5))
        self.stop_at = float(rospy.get_param("~stop_at", -1.0))
        self.stopped_by_inject = False
        self.pub_onset = rospy.Publisher("~fault/onset", String, queue_size=5, latch=True)
        rospy.Subscriber("~fault/inject", String, self._on_inject, queue_size=10)
        self.pose = None
        self.pose_received = None
        self.loop_time = rospy.get_rostime()
        self.pub_reading = rospy.Publisher(READING_TOPIC, ProbeReading, queue_size=10)
        self.pub_cps = rospy.Publisher(CPS_TOPIC, Float64, queue_size=10)
        self.pub_truth = rospy.Publisher(GROUND_TRUTH_TOPIC, PointStamped, queue_size=1, latch=True)
        rospy.Subscriber("/%s/measured_cp" % self.arm, PoseStamped, self._on_pose, queue_size=1)
        self._publish_truth()
        rospy.loginfo("gamma_probe_sim: arm %s, target %s m, %s, activity x%g",
                      self.arm, self.target.tolist(), noise.describe(), params.activity_scale)

    def _on_inject(self, msg):
        kind = msg.data.strip()
        if kind not in ("stop", "resume"):
            rospy.logwarn("gamma_probe_sim: ~fault/inject: unknown fault %r (stop, resume)" % kind)
            return
        self.stopped_by_inject = kind == "stop"
        rospy.logwarn("gamma_probe_sim: fault injection: %s" % kind)
        # In lockstep the onset is the reading loop's last step (a callback's thread may lag a tick).
        onset = self.loop_time if lockstep.active() else rospy.get_rostime()
        self.pub_onset.publish(String(json.dumps({"kind": kind, "t": onset.to_sec()})))

    def _on_pose(self, msg):
        self.pose = pose_to_matrix(msg.pose)
        # In lockstep the mock's stamp is the tick of the delivery (this thread's clock may lag it).
        stamped = lockstep.active() and not msg.header.stamp.is_zero()
        self.pose_received = msg.header.stamp if stamped else rospy.get_rostime()

    def _publish_truth(self):
        msg = PointStamped()
        msg.header.stamp = rospy.get_rostime()
        msg.header.frame_id = "%s_base" % self.arm
        msg.point.x, msg.point.y, msg.point.z = self.target.tolist()
        self.pub_truth.publish(msg)

    def _poll_target(self):
        try:
            target = parse_target(rospy.get_param("~target"))
            seed = int(rospy.get_param("~seed", self.seed))
        except (KeyError, ValueError, TypeError) as exc:
            rospy.logwarn_throttle(5.0, "gamma_probe_sim: keeping the target: %s" % exc)
            return
        if not np.allclose(target, self.target) or seed != self.seed:
            # The noise restarts from ~seed with each new source (or seed), so that an episode's
            # noise does not depend on how long the bench ran before it.
            self.target, self.seed = target, seed
            self.probe.rng = np.random.default_rng(seed)
            self._publish_truth()
            rospy.loginfo("gamma_probe_sim: target moved to %s m (noise seed %d)", target.tolist(), seed)

    def spin(self):
        start = rospy.get_rostime()
        rate = rospy.Rate(self.rate)
        period_ns = int(round(1e9 / self.rate))
        poll_every = max(int(self.rate / 2), 1)
        cycle = 0
        while not rospy.is_shutdown():
            cycle += 1
            # In lockstep the readings are on a grid of absolute simulated time (see spin's
            # sleep), and so are the polls of ~target, whenever the bench started.
            index = rospy.get_rostime().to_nsec() // period_ns if lockstep.active() else cycle
            if index % poll_every == 0:
                self._poll_target()
            now = self.loop_time = rospy.get_rostime()
            stopped = (self.stop_at >= 0 and (now - start).to_sec() >= self.stop_at) or self.stopped_by_inject
            fresh = self.pose is not None and (now - self.pose_received).to_sec() <= self.max_pose_age
            if stopped:
                rospy.logwarn_once("gamma_probe_sim: fault injection: no more readings (~stop_at)")
            elif not fresh:
                rospy.logwarn_throttle(5.0, "gamma_probe_sim: no recent /%s/measured_cp (the dVRK publishes "
                                            "none while DISABLED): no reading" % self.arm)
            else:
                cps, counts, _ = self.probe.read(self.pose, self.target)
                msg = ProbeReading()
                msg.header.stamp = now
                msg.header.frame_id = "gamma_probe_tip"
                msg.cps, msg.counts, msg.dwell_s = cps, counts, self.probe.noise.dwell_s
                self.pub_reading.publish(msg)
                self.pub_cps.publish(Float64(cps))
            try:
                if lockstep.active():
                    lockstep.sleep_until_ns(lockstep.grid_after(rospy.get_rostime().to_nsec(), period_ns))
                else:
                    rate.sleep()
            except rospy.ROSInterruptException:
                break


def main():
    dump_stacks_on_sigusr1()
    rospy.init_node("gamma_probe_sim")
    lockstep.join(lockstep.SENSORS)  # before any topic: in lockstep it reads the pose of this tick
    try:
        node = ProbeSimNode()
    except (ValueError, KeyError) as exc:
        rospy.logfatal("gamma_probe_sim: %s" % exc)
        raise SystemExit(2)
    node.spin()
