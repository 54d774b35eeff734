# Kinematics of the PSM holding the drop-in gamma probe (read by PsmKinematics.from_config).
#
# probe: pose of the probe-tip frame in the jaw-tip frame (the dVRK jaw-tip frame, i.e. the
# end of the modified-DH chain after the tool-tip offset; its z axis points out of the jaws).
# The probe-tip frame's origin is the probe's tip (its detector face) and its +z axis is the
# probe's viewing axis. The probe is held in the ProGrasp jaws, so this is a fixed transform
# that depends on how it is gripped: measure it for your set-up.
# Default (our choice, not a measured value): the tip 20 mm ahead of the jaw tip along the jaw
# z axis, with the probe frame aligned with the jaw frame (viewing along the jaw z axis).
probe:
  xyz: [0.0, 0.0, 0.02]   # metres, in the jaw-tip frame
  rpy: [0.0, 0.0, 0.0]    # radians: fixed-axis roll (x), pitch (y), yaw (z), as in a URDF origin
