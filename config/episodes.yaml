# Episode set-up of the batched simulator and of the evaluation (dvrk_radioguide.episodes).
# Everything an episode depends on is here, in one place; docs/episodes.md gives the reasons.
# Strict: an unknown key or section is an error that names it.

start:
  # Joint configuration at which every episode starts (dVRK order: yaw, pitch, insertion (m),
  # roll, wrist pitch, wrist yaw). The home pose with the instrument drawn back 40 mm
  # (insertion 0.08 m instead of 0.12 m): the probe looks straight down the shaft (-z of
  # PSM_base) into the workspace, and the nominal target then sits in the middle of the
  # insertion range, so the target spread is cut by the joint limits as little as possible.
  joints: [0.0, 0.0, 0.08, 0.0, 0.0, 0.0]

target:
  # Nominal target, in the start pose's probe frame: 45 mm from the probe tip, 30 deg off the
  # probe axis, tilted towards azimuth 90 deg about the axis from the probe frame's x axis
  # (at the start pose that is +x of PSM_base, the outer-yaw direction). The middle of the
  # paper's real dVRK runs (30-60 mm, 0-60 deg).
  distance_mm: 45.0
  angle_deg: 30.0
  azimuth_deg: 90.0

spread:
  # Isotropic normal offsets from the nominal target, standard deviation sigma (the paper's
  # randomization ranges).
  sigmas_mm: [30.0, 50.0, 70.0]
  # A drawn target is redrawn when it is closer than this to the start tip ...
  min_start_distance_mm: 5.0
  # ... or when it lies less than this far in front of the start tip's detector face, along
  # the start probe axis: the source is in the phantom (tissue) the probe looks down into, not
  # in the gas above it. Behind the face the probe model gives background only, so no method
  # could find such a source from its signal (the paper's formula taken literally gives
  # negative rates there instead; see docs/episodes.md).
  min_depth_mm: 5.0
  # ... or when the probe tip cannot be put on it within the joint limits shrunk by these
  # margins (batched IK, see docs/episodes.md).
  margin_rad: 0.05      # revolute joints
  margin_m: 0.005       # insertion
  # Give up (an error) if a target is still unreachable after this many draws.
  max_draws: 200

success:
  # The paper's rule: the probe tip within radius_mm of the source at any step, with at most
  # max_phase2_steps steps after Phase I.
  radius_mm: 5.0
  max_phase2_steps: 150
  # Our cap on Phase I (the whole episode in scan mode, which the paper does not bound: its
  # scan steps are "High"): 1000 steps = 100 s at 10 Hz.
  max_phase1_steps: 1000
  # The Bayesian modes are judged by probe time instead: one budget for the whole episode, no
  # phase caps (3000 steps = 300 s at 10 Hz; evaluate.py --time-budget-s overrides it there).
  budget_steps: 3000

# Noise settings selected by name (--noise). The Gaussian sizes of `paper` are in
# config/probe.yaml (noise.sigma_abs, noise.sigma_rel).
noise_paper:
  # The paper-like low-noise setting: its "simulated background noise", far below counting
  # statistics. Reproduces the paper's set-up; it is not a realistic probe.
  activity_scale: 1.0
  background_scale: 1.0
  dwell_s: 0.1
noise_poisson:
  # Realistic counting statistics: counts ~ Poisson(rate * dwell_s), at the activity of the
  # paper's Co-57 calibration source (activity_scale 1, about 87 cps at contact) and one 0.1 s
  # dwell per 10 Hz control step.
  activity_scale: 1.0
  background_scale: 1.0
  dwell_s: 0.1

evaluation:
  runs: 3200           # per mode and spread: the paper's 50 sets of 64 environments
  seed: 0
  batch_size: 64       # arms stepped together: 64, 128 and 256 ran equally fast here (docs/episodes.md)
  dtype: float64       # the evaluation's simulator and controllers run in float64
