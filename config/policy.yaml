# The Phase II PPO policy: observation, network, reward and training (dvrk_radioguide.policy,
# rewards, ppo, training_env; docs/policy.md). Strict: an unknown key is an error.
# A trained policy file records the observation and network sections it was trained with and
# the controller uses those, so editing this file does not change a shipped policy.

observation:
  history_steps: 4        # k: readings and tips of the last k steps
  # Largest joint change per 0.1 s step (yaw, pitch rad; insertion m; roll, wrist pitch, wrist
  # yaw rad): 0.3 rad/s and 40 mm/s, far inside the PSM's tracking tolerance (20 deg, 20 mm)
  # and move_jp limits (90 deg/s, 0.2 m/s).
  action_max: [0.03, 0.03, 0.004, 0.1, 0.1, 0.1]
  joint_margin: [0.02, 0.02, 0.002, 0.02, 0.02, 0.02]   # setpoints stay this far inside the limits
  goal_clip_mm: 20.0      # joint-step feature: tip error clipped to this
  # The tip's goal in that feature: this far short of the estimate along the probe axis, so the
  # tip stops with the source ahead of its face (behind it the probe reads background only and
  # the stop rule cannot fire); without it 59 % of 128 hybrid runs at 70 mm reached the source
  # but ran to the step cap undeclared.
  goal_standoff_mm: 2.0
  goal_clip_deg: 30.0     # and the axis rotation to this
  damping: 0.001

network:
  hidden: [64, 64]        # actor and critic, tanh
  log_std_init: -0.5

reward:
  # The paper's composite: -lambda_d |P - T| + lambda_f F - lambda_q |qdot| + lambda_s [success].
  distance_scale_mm: 100.0   # |P - T| in units of 100 mm
  lambda_d: 1.0
  lambda_f: 0.1              # the paper's
  lambda_f_signal_only: 1.0  # weight of F in the signal-only variant
  lambda_q: 0.01             # times the mean |qdot| in units of the action bound per step
  lambda_s: 10.0             # bonus when the tip is within success_radius_mm
  fault_penalty: 10.0        # a tracking fault (never seen with the bounded actions)
  success_radius_mm: 5.0

ppo:
  gamma: 0.99
  gae_lambda: 0.95
  clip: 0.2
  epochs: 4
  minibatches: 4
  learning_rate: 0.0003
  value_coef: 0.5
  entropy_coef: 0.0
  max_grad_norm: 0.5
  rollout_steps: 32         # env steps per update (times envs)

training:
  envs: 256
  sigmas_mm: [30.0, 50.0, 70.0]   # each episode draws its spread from these
  noise: paper
