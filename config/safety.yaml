# The safety envelope (dvrk_radioguide.safety): every joint command of every mode passes it, on
# the robot (hybrid_localize.py, before each servo_jp) and in the batched evaluation. There is no
# switch to turn it off. Strict: an unknown key is an error that names it. docs/safety.md explains.

envelope:
  joint_margin_rad: 0.02      # margin inside each revolute joint limit (rad)
  joint_margin_m: 0.002       # margin inside the insertion limits (m)
  # Largest change of each joint per 0.1 s control cycle (rad, rad, m, rad, rad, rad). The method's
  # own largest moves: a Phase I reorient turns the wrist up to ~70 deg in one cycle, the outer
  # joints < 9 deg, the insertion < 11 mm.
  max_joint_step: [0.17, 0.17, 0.012, 1.6, 1.6, 1.6]
  max_tip_speed_m_s: 0.15     # largest probe-tip speed (m/s): 15 mm per 0.1 s cycle
  # Cartesian box around the start pose, in the start probe frame: along the probe axis (into the
  # phantom), back against it, and across it. Set it to your phantom; the defaults hold the
  # evaluation's whole 70 mm target spread.
  box_below_m: 0.20
  box_above_m: 0.06
  box_side_m: 0.25
