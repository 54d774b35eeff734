# A probe unlike config/probe.yaml's (26.5 mm, 173.78, 0.29, r 5 mm), for the rostest in which the
# simulated probe and the node both take it as ~probe_config (instrument_and_probe.test).
probe_model:
  l_mm: 31.0
  c1: 140.0
  c2: 0.45
  r_mm: 4.0
  activity_scale: 1.0
  background_scale: 1.0

noise:
  kind: paper
  dwell_s: 0.1
  sigma_abs: 0.01
  sigma_rel: 0.02

kalman:
  q: 2.0
  r_mode: auto
  r_fixed: 1.0
  rate_floor: 1.0
