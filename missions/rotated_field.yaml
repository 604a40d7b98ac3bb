# A coffee block whose rows run 25 deg east of north, given by its corner, heading and size.
# 30 rows 3.5 m apart (105 m across) x 50 plants 1.5 m apart (75 m along the rows).
name: rotated-field
description: Rotated 30-row block near Franca, SP; the grid follows the rows, not north.
field:
  corner: {lat: -20.5400, lon: -47.4010}   # col 0, row 0: the start of the first row
  heading_deg: 25                          # compass bearing of the rows
  width_m: 105                             # across the rows (10 columns of 10.5 m)
  length_m: 75                             # along the rows (10 rows of 7.5 m)
  ground_alt_amsl_m: 1000
grid: {cols: 10, rows: 10}
capture_grid: {cols: 5, rows: 5}
altitudes: {scout_m: 15, capture_m: 4, orbit_passes_m: [0.5, 2.0]}
speeds: {cruise_m_s: 5.0, capture_m_s: 2.0, climb_m_s: 2.0}
scout: {route: value-coverage, steps: 200}
capture: {steps: 50, top_k: 5}
orbit: {radius_m: 1.2, azimuths: 6}
geofence: {margin_m: 15, max_alt_m: 40}
battery: {reserve_frac: 0.25, capacity_min: 20}
safety: {min_clearance_m: 0.5, link_loss_timeout_s: 10, command_retries: 3}
vehicles:
  - {name: scout, role: scout, backend: sim}
  - {name: capture, role: capture, backend: sim}
policy: ../policies/demo.aqrpkg
output: ../runs/rotated-field
sim:
  seed: 1
  wind: {mean_m_s: 4.0, direction_deg: 200, gust_sigma_m_s: 1.0, gust_tau_s: 5.0}
  gps: {sigma_m: 1.0, bias_sigma_m: 1.5, bias_tau_s: 30.0}
