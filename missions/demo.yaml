# The demo: two simulated drones over a 30-row coffee block near Franca, SP, Brazil.
# Check it with `aqr-fly check missions/demo.yaml`; every key is described there and in
# the README's mission-file reference. Paths are relative to this file's folder.
name: demo
description: Scout + capture pair over a 104 m x 78 m block, built-in simulator.
field:                        # a lat/lon box (Eq. 7), or corner + heading_deg + width_m + length_m
  bounds: {lat_min: -20.5400, lon_min: -47.4010, lat_max: -20.5393, lon_max: -47.4000}
  ground_alt_amsl_m: 1000
grid: {cols: 10, rows: 10}    # the scout's Q-table grid
capture_grid: {cols: 5, rows: 5}
altitudes: {scout_m: 15, capture_m: 4, orbit_passes_m: [0.5, 2.0]}   # above the ground
speeds: {cruise_m_s: 5.0, capture_m_s: 2.0, climb_m_s: 2.0}
scout:
  route: value-coverage       # or greedy (the paper, literal) or lawnmower
  steps: 200
  detector: model             # the package's ONNX detector on the camera; oracle: the sim's sensor
  confidence: 0.25
  camera: {source: sim, width: 640, height: 360, hfov_deg: 60, pitch_deg: -90, period_s: 1.5}
capture: {steps: 50, top_k: 5}
orbit: {radius_m: 1.2, azimuths: 6}
geofence: {margin_m: 15, max_alt_m: 40}      # or polygon: [[lat, lon], ...]
battery: {reserve_frac: 0.25, capacity_min: 20}
safety: {min_clearance_m: 0.5, link_loss_timeout_s: 10, command_retries: 3}
vehicles:
  - {name: scout, role: scout, backend: sim}
  - {name: capture, role: capture, backend: sim}
policy: ../policies/demo.aqrpkg
output: ../runs/demo
sim:
  seed: 0
  wind: {mean_m_s: 3.0, direction_deg: 270, gust_sigma_m_s: 1.0, gust_tau_s: 5.0}
  gps: {sigma_m: 1.0, bias_sigma_m: 1.5, bias_tau_s: 30.0}
