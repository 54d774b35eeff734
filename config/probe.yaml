# The simulated gamma probe: response model, counting noise, CPS smoothing.
# Read by dvrk_radioguide.probe_model / counting_noise / cps_filter (strict: an unknown key or
# section is an error). See docs/probe_model.md. Every published figure states noise.kind,
# probe_model.activity_scale, noise.dwell_s and probe_model.r_mm.

probe_model:
  # Corrected Solid Angle Model, eqs. (1)-(2) of the paper, lengths in mm, rates in cps.
  # l_mm, c1, c2: the paper's least-squares fit to its Co-57 check-source calibration
  # (40 positions, 36 valid; RMSE 2.78 cps, R^2 0.97).
  l_mm: 26.5
  c1: 173.78
  c2: 0.29
  # Effective detector radius: NOT in the paper. Our choice: a drop-in probe has to pass a 12 mm
  # trocar, so its housing is at most 12 mm across; less about 1 mm of housing and shielding
  # each side leaves a crystal of about 10 mm diameter, r = 5 mm. It sets the on-axis fall-off
  # (d = 10 mm: 9.5 cps at r = 5 against 4.0 at r = 3 and 16.0 at r = 7) and the cone
  # atan(2r/l) = 20.7 deg within which f = 1 (docs/probe_model.md, "Signal budget").
  # The contact rate C1/2 + C2 = 87.2 cps does not depend on r.
  r_mm: 5.0
  # Source activity relative to the paper's calibration source (multiplies the C1 term) and
  # background relative to C2.
  activity_scale: 1.0
  background_scale: 1.0

noise:
  # none | paper | poisson.
  # paper: the paper's "simulated background noise", a Gaussian of sigma_abs cps plus
  #   sigma_rel times the rate, clipped at 0. Its size is our choice (the paper gives none): the
  #   paper's 50-70 mm results need a noise far below counting statistics (at 1 cps: sd 0.022 cps
  #   here, against 3.2 cps for Poisson at 0.1 s dwell). Measured with the scan baseline, 256 runs
  #   per spread (scripts/evaluate.py --mode scan --runs 256 --sigma-abs S): S = 0.05 cps gave
  #   0.90 / 0.67 / 0.45 success at 30 / 50 / 70 mm, S = 0.01 cps 0.996 / 0.945 / 0.895 (the
  #   paper: 0.97 / 0.96 / 0.94). Default here so the demo reproduces the paper's setting;
  #   realistic runs use poisson and say so.
  # poisson: counts ~ Poisson(rate * dwell_s), reading = counts / dwell_s.
  kind: paper
  dwell_s: 0.1        # one reading per 10 Hz control step
  sigma_abs: 0.01     # cps (paper noise)
  sigma_rel: 0.02     # fraction of the rate (paper noise)

kalman:
  # Random-walk Kalman filter on the reading (docs/probe_model.md).
  # q = 2 cps^2 per step: measured on Poisson readings at 0.1 s dwell (2000 seeded streams,
  # 5 cps then 20 cps): filtered RMSE 0.35 (5 cps) and 0.22 (20 cps) of the raw RMSE on the flat
  # parts, and the mean response within 10% of the new level 16 steps (1.6 s) after the step.
  # q = 3 follows in 12 steps but smooths less (0.39 of raw at 5 cps, up to 0.63 on one
  # stream); q = 1 smooths more (0.28) but needs 23 steps.
  q: 2.0
  # auto: R from the noise model (poisson: max(x, rate_floor) / dwell_s; paper: its variance),
  # a fixed r_fixed when the noise model is none. noise: always from the noise model. fixed.
  r_mode: auto
  r_fixed: 1.0        # cps^2
  # R never uses an estimate below 1 cps: at the 0.29 cps background a 0.1 s reading is 0 or
  # 10 cps, and an estimate near 0 would set R near 0, so the filter would copy every reading.
  rate_floor: 1.0
