# One reading of a gamma probe: what it counted over a dwell window that ends at header.stamp.
# The simulated probe (gamma_probe_sim.py) publishes it; a driver for a real probe would too.
Header header
float64 cps       # count rate over the window, counts per second (the value the method uses)
uint32 counts     # raw counts in the window; 0 where the source of the reading gives only a rate
float64 dwell_s   # length of the window in seconds
