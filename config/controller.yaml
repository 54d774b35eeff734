# Localisation controllers (dvrk_radioguide.modes.make_controller). Strict: an unknown section or
# key is an error. Distances in mm here (probe-model scale), angles in degrees.

scanner:
  # Phase I adaptive scanning (dvrk_radioguide.scanner), as in the paper's Phase I section.
  grid_size: 5            # 5 x 5 grid of pitch/yaw offsets (the paper's); odd
  alpha0_deg: 30.0        # first round's half-range alpha_0 (paper: 30 deg)
  gamma: 0.8              # alpha_{i+1} = gamma * alpha_i (paper: 0.8)
  alpha_min_deg: 10.0     # floor on alpha (ours; first reached in round 7, i.e. only in scan mode)
  min_rounds: 2           # Phase I always scans this many rounds (paper: 2, i.e. 52 steps)
  max_rounds: 5           # more rounds while the blurred peak is on the grid's edge, up to this (ours)
  # Reading per grid point: raw (default) or filtered. The Kalman filter needs more than a
  # dozen steps to follow a jump in rate (config/probe.yaml) and the probe jumps between grid
  # points every step, so a filtered grid smears along the visit path; the blur below is the
  # paper's smoothing.
  grid_cps: raw
  blur_sigma_cells: 1.0   # Gaussian blur sigma in cells; normalised over the valid cells (0: off)
  # Peak: plateau (default) takes the tied cell nearest the middle of the tied cells, argmax the
  # strict maximum (ties to the cell nearest the centre). Cells tie with the maximum when within
  # tie_tolerance of the grid's spread or tie_noise_sd noise sd of a blurred cell (noise model).
  # Why: within the probe's cone atan(2r/l) = 20.7 deg the model's rate does not depend on the
  # angle, so several cells read the same up to noise, and a strict argmax then picks a cell at
  # random up to 20 deg off. Tuned in closed loop (perfect tracking, paper noise, 64 arms, source
  # 30/50/70 mm, up to 40 deg off axis): argmax 70 % at 50 mm; plateau 0.2/off 100 % at 50 mm
  # but 45 % at 70 mm; plateau 0.1 / 3 sd: 100 % at 30, 50 and 70 mm.
  peak_rule: plateau
  tie_tolerance: 0.1
  tie_noise_sd: 3.0
  # Advance after each round: this fraction of the on-axis distance that the probe model gives
  # for the blurred peak rate at the believed activity, clipped to [min, max] mm. The cap keeps
  # a step within what the arm follows in one 0.1 s cycle.
  advance_fraction: 0.5
  advance_min_mm: 1.0
  advance_max_mm: 10.0
  ik_max_iters: 50        # batched damped-least-squares IK iterations per grid/advance pose

angle_module:
  # Fit of the Corrected Solid Angle Model to the probe history (dvrk_radioguide.angle_module):
  # source position and activity by batched Levenberg-Marquardt.
  iterations: 15              # fixed LM iterations (10 already converge on scan histories; more cost time)
  lambda0: 0.01               # initial damping, relative to the normal matrix's diagonal
  max_step_mm: 20.0           # largest position update per iteration
  fd_step_mm: 1.0e-4          # forward-difference step of the position Jacobian
  sigma_floor_cps: 0.05       # added to each reading's sd; the only weight when the noise is 'none'
  activity_prior_rel_sigma: 1.0  # Gaussian prior on the activity, sd relative to the believed one (0: none)
  activity_min: 1.0e-3        # activity bounds, relative to the believed activity
  activity_max: 1000.0
  # Extra starts at restart_radius_mm around the chosen one, iterated together (cost x (1 +
  # restarts)); the cone's kink in f(alpha) leaves shallow local minima: on 1024 noiseless
  # Phase-I-like histories, 4 of 1024 fits ended > 1 mm off without restarts, none with 4.
  restarts: 4
  restart_radius_mm: 5.0
  min_samples: 8              # fewer usable samples: no fit, ok false
  chi2_max: 4.0               # reduced chi^2 above this: ok false
  init_distance_min_mm: 5.0   # Phase I start: tip + clip(implied distance) * peak axis
  init_distance_max_mm: 120.0

stop_rule:
  # "Localised" from observations only (dvrk_radioguide.stop_rule).
  max_distance_mm: 3.0    # estimated source within this of the tip
  max_sigma_mm: 1.5       # and the estimate's sqrt(trace cov) at most this
  # and the probe pointing at it: estimate at most this far off the axis. Without it, one of
  # 512 seeded Poisson histories (activity 20) was declared 9.6 mm from the source (a weaker
  # source fitted 1.4 mm away, 42 deg off axis); with it, none in five seeds.
  max_angle_deg: 30.0
  level_fraction: 0.5     # and the reading level >= this fraction of the model's rate at the estimate
                          # (its distance, its angle from the axis the level was read along, its activity)
  min_cps: 2.0            # and the reading level >= this

scan:
  # The adaptive-scanning baseline (mode 'scan'): rounds until localised or the cap.
  max_steps: 600          # step cap (the paper's success criterion uses 150; scanning needs more)
  history_capacity: 156   # the angle module fits the latest 156 samples (6 rounds)
  warm_start: true        # each fit also starts from the previous estimate
  # Between rounds (ours, beyond the paper's Phase I, which fixes only its first rounds):
  # a peak on the grid's edge means the direction was not bracketed: reorient without advancing
  # and keep alpha (instead of advancing in a direction that may be off by more than alpha).
  turn_on_edge: true
  # A round whose blurred peak fell below this fraction of the best earlier round's means the
  # probe passed or lost the source: go back to that round's peak pose and rescan from alpha0
  # (0: off). With both, evaluate.py --mode scan --sigma-mm 30 --runs 128 (paper noise) went from
  # 76 % to 81 % success, no false self-stop; the misses are sources > 75 deg off the start axis
  # or > 90 mm away, where the 0.1 s readings hold no usable signal.
  backtrack_fraction: 0.5

hybrid:
  # Phase I scanning (section scanner, the paper's rule), then the PPO policy (docs/policy.md).
  policy_path: policies/hybrid_ppo.pt   # relative to the package root
  history_capacity: 156   # the refits use the latest 156 samples (Phase I's 52 and more)
  # Phase II refits of the estimate: warm-started from the last one, every refit_every steps,
  # refit_iterations LM iterations and refit_restarts extra starts (scripts/benchmark_policy.py
  # measures their cost at batch 1). The stop rule is applied after each refit.
  refit_every: 2
  refit_iterations: 10
  refit_restarts: 2
  max_phase2_steps: 150   # the paper's 150 steps after Phase I
  # Settle (not learned; off in training): once the estimate is within settle_distance_mm and
  # its sigma_mm <= settle_sigma_mm, step straight to 2 mm short of it with the axis on it, so the
  # stop rule can declare (the policy alone tends to pass the source: on 128 runs at 70 mm it
  # reached 5 mm in 93 % but declared in 7 %). 0: off.
  settle_distance_mm: 10.0
  settle_sigma_mm: 1.5

drl:
  # The PPO policy alone from the start pose (no scanning). Its first estimate is a guess
  # init_distance_mm along the probe axis, refitted from the history as it grows.
  policy_path: policies/hybrid_ppo.pt
  history_capacity: 156
  refit_every: 2
  refit_iterations: 10
  refit_restarts: 2
  max_phase2_steps: 150
  settle_distance_mm: 10.0
  settle_sigma_mm: 1.5
  init_distance_mm: 50.0

# -- The Bayesian searcher (modes bayes and hybrid_bayes: control/bayes_mode.py) -------------

bayes_prior:
  # Where the source may be before any reading. Default: the episodes' target spread
  # (config/episodes.yaml): the nominal target 45 mm from the start tip, 30 deg off the start
  # axis at azimuth 90 deg, isotropic (sigma_scales below), sources at least min_depth_mm in front
  # of the start detector face. One sigma for every spread: the widest, 70 mm (a narrower prior
  # than the sources' spread would miss the outer ones; docs/results_poisson.md measures the
  # matched one).
  distance_mm: 45.0
  angle_deg: 30.0
  azimuth_deg: 90.0
  sigma_mm: 70.0
  # The position prior's shape: an equal-weight mixture of Gaussians about that centre with sds
  # sigma x each scale (sigma: sigma_mm, or point_sigma_mm below); a scale may repeat to weigh
  # more, [1.0] is one Gaussian. This one, 30 mm a third and 70 mm two thirds (sd 60 mm per
  # axis), puts more mass near the centre than one 70 mm Gaussian and keeps two thirds of it at
  # that width: it found more sources at 30 mm and at half the activity, and within the noise as
  # many at 50 and 70 mm (docs/results_poisson.md, "The thirteenth pass").
  sigma_scales: [0.428571, 1.0, 1.0]
  min_depth_mm: 5.0
  # true: only sources the probe tip can be put on (the joint limits, the wrist straight or turned
  # up to 85 deg; no search touches a source elsewhere). Off: with it the searcher found no more
  # sources (docs/results_poisson.md).
  within_reach: false
  # A pre-operative estimate instead: [x, y, z] in the arm's base frame (m), with its sd (mm).
  point_base_m: []
  point_sigma_mm: 20.0
  # The activity is unknown: log-uniform between these (x the calibration source, ~87 cps at
  # contact). Two decades; 0.1 rather than lower because every weaker-source hypothesis must be
  # ruled out from close by, which the search pays for.
  activity_min: 0.1
  activity_max: 20.0

bayes_posterior:
  # The particle filter (control/bayes_posterior.py): particles over position and log
  # activity, exact likelihood of every reading, tempering, resampling and MH moves.
  particles: 512          # 1024 found no more overall (more at 70 mm, fewer elsewhere; with twice
                          # the MH budget no more at 70 mm, in 3x the time) (docs/results_poisson.md)
  ess_fraction: 0.5       # resample when the effective sample size falls below half
  mh_steps: 2             # MH moves owed per particle after a resampling
  background_moves: 32    # ... and per arm and cycle besides, so the cloud keeps exploring
  mh_budget: 262144       # particle x entry evaluations per cycle (and tempering stage) at most
  mh_min_chunk: 16
  mh_scale: 1.19
  birth_fraction: 0.25    # data-driven proposals in the view of recent bright readings
  birth_readings: 16
  birth_range_mm: [2.0, 80.0]
  birth_cone_deg: 40.0
  birth_defensive: 0.3
  max_stages: 60          # tempering stages per reading at most
  merge_tol_mm: 0.1       # a reading where the last one was (a dwell) joins its history entry
  merge_tol_deg: 0.2
  history_chunk: 32768
  compute_dtype: float32  # the MH history likelihood and the planner's rates (2.5x faster)

bayes_planner:
  # Candidate poses scored by information per second (control/bayes_planner.py).
  # Posterior draws the candidate poses are built around: 8, and more for a wider prior, as its
  # cross-section, 8 x (sigma / 35 mm)^2: 8 at 30 mm, 16 at 50 mm, 32 at the node's 70 mm. 32 draws
  # at 70 mm found 0.71 of the sources, 8 draws 0.62 (docs/results_poisson.md, "The fifth pass").
  targets: 8
  targets_sigma_mm: 35.0
  standoffs_mm: [30.0, 15.0, 6.0]
  max_travel_mm: 60.0     # candidates on the line from the tip; those down the shaft are never cut short
  retreat_mm: [20.0, 40.0] # and the tip drawn back along the shaft, the wrist straight
  # Sources just under the start face beside the start are the ones found least: from a tip at
  # or below the face the wrist cannot turn the probe up at them, and down the shaft sees only a
  # thin column under them. For such draws (no line from the tip can look at them) only, also
  # candidates on the line from a point this far above the start tip: oblique looks from above
  # the face ([]: none). With them, at 70 mm 0.40 of the sources by 120 s against 0.37; they
  # stayed off until the stop's audit (bayes.stop_audit_draws) caught the false declarations
  # they led to (docs/results_poisson.md, "The fourteenth pass" and "The fifteenth pass").
  anchor_heights_mm: [30.0]
  mi_bins: 128
  horizon_s: 2.0
  tip_speed_mm_s: 120.0
  turn_speed_deg_s: 400.0
  travel_weight: 1.0      # share of the travel time counted as time without information
  # detect_radius_mm > 0: while the 95 % radius is above it, a look is scored by how well it tells
  # the source from the background (search theory's detection function) per second, not by its
  # information. Off: with 120 mm it found sources sooner at a 30 mm spread (by 120 s 0.72 against
  # 0.64) and fewer at 70 mm (79 against 91 of 128) (docs/results_poisson.md, "The eleventh pass").
  detect_radius_mm: 0.0
  keep_bonus: 0.15
  max_wrist_deg: 70.0
  joint_margin_rad: 0.05
  insertion_margin_m: 0.005
  box_margin_mm: 5.0

bayes:
  max_steps: 3000         # 300 s at 10 Hz
  seed: 0
  dwell_s: 0.0            # 0: the noise model's dwell where an observation has none
  min_dwell_cycles: 5     # stop and stare: hold a reached goal this long, then plan again
  max_plan_age: 15
  step_mm: 12.0           # the tip's setpoint steps this far per cycle (from the last setpoint) ...
  max_lead_mm: 12.0       # ... at most this far ahead of the tip (the envelope allows 15 mm and 12 mm of insertion).
                          # The arm trails its setpoint by ~2 mm, so it moves ~10 mm per cycle; 14 moves it
                          # 11.5 mm, but the faster passes found no more sources (docs/results_poisson.md).
  turn_deg: 40.0
  ik_iterations: 3
  ik_damping: 0.002
  rotation_weight_m: 0.03
  # Endgame and stop rule (from the posterior alone, no ground truth):
  approach_radius_mm: 5.0     # 95 % radius at most this: go to the estimate
  approach_standoff_mm: 1.0   # ... and stand this far short of it: near the face the rate falls
                              # about exponentially with depth (ln g slope -0.20 to -0.26 /mm over
                              # 0-8 mm), so a farther, brighter source reads the same from every pose
                              # along the axis and the cloud's depth tail stays; at 2 mm short the
                              # stop rule had only 1.5 mm of it to spare (docs/results_poisson.md)
  stop_radius_mm: 3.5         # declare when P(source within 3.5 mm of the tip) >= 0.99 (1.5 mm inside the 5 mm success radius)
  stop_probability: 0.99
  stop_bayes_factor: 100.0    # ... and the readings raised those odds 100-fold over the prior's
  confirm_cycles: 3           # ... for 3 cycles in a row, the tip held at the goal
  confirm_turn_deg: 30.0      # ... and again from a second view turned 30 deg about the estimate
  max_stare_cycles: 20        # held 2 s at one view without confirming: take the other view
  stop_max_surprise: 3.0      # ... each reading within 3 sd of what the posterior predicted
  # ... and an audit of the cloud first (control/posterior_audit.py): 4096 fresh draws, half about
  # the particles and half within 30 mm of the tip, weighted by the exact posterior, must also put
  # stop_probability within stop_radius_mm of the tip; if not, the arm does not declare and the
  # draws, resampled, become its cloud. Why: a cloud can collapse within a second onto a weak
  # source just ahead of the tip while the readings come from a stronger one 6-8 mm aside, seen
  # 50-80 deg off the axis, where no particle is left (docs/results_poisson.md, "The fifteenth
  # pass"). One audit per declaration, 50-200 ms. 0: off.
  stop_audit_draws: 4096
  stop_audit_reach_mm: 30.0
  hold_tol_mm: 1.0
  # travel_look_draws > 0: on the way to a goal (more than travel_look_min_mm off), the axis turns
  # each cycle towards whichever of that many posterior draws a travel_look_s reading says most
  # about (or the goal's axis, or stays as it is). Off: with 8 it found more sources at a 30 mm
  # spread (0.94 against 0.91) and fewer at 50 and 70 mm (docs/results_poisson.md, "The tenth pass").
  travel_look_draws: 0
  travel_look_min_mm: 15.0
  travel_look_s: 0.5
