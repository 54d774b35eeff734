# Mock dVRK PSM (scripts/mock_psm.py) and the batched simulator's arm model.

# Servo tracking of each joint (dvrk_radioguide.joint_model.ServoJointModel):
# a pure delay, then a first-order low-pass per joint.
joint_model:
  # A dVRK PSM's joint position loop (PID at 1.5 kHz) tracks a small servo_jp step within a
  # few tens of ms. 10 Hz gives a time constant of 1/(2 pi 10) = 16 ms, so 95 % of a step is
  # reached ~50 ms after the delay; the homing and move_jp profiles then lag by well under the
  # PID tracking tolerance, as on the real arm.
  bandwidth_hz: 10.0
  # One period of the 100 Hz ROS bridge between a servo_jp message and the measured_js that
  # first shows its effect. Rounded to whole ticks of dt.
  latency_s: 0.01
  # Model tick: the rate of the dVRK's periodic topics (100 Hz); the simulator steps ten
  # ticks per 0.1 s decision.
  dt: 0.01
