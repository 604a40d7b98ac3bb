# One PX4 vehicle flying both roles, reached through MAVSDK. Start PX4 SITL first
# (e.g. `make px4_sitl sihsim_quadx` in PX4-Autopilot: no Gazebo needed); its default
# home is in Zurich, so the field sits just north-east of it. For a real drone, change
# the field and the connection (e.g. serial:///dev/ttyACM0:57600 for a telemetry radio).
name: px4-sitl
field:
  bounds: {lat_min: 47.39780, lon_min: 8.54565, lat_max: 47.39850, lon_max: 8.54704}
  ground_alt_amsl_m: 488
grid: {cols: 10, rows: 10}
capture_grid: {cols: 5, rows: 5}
altitudes: {scout_m: 15, capture_m: 4, orbit_passes_m: [0.5, 2.0]}
speeds: {cruise_m_s: 5.0, capture_m_s: 2.0, climb_m_s: 2.0}
# PX4 SITL renders no camera here: the scout senses with the plantation's oracle. On a
# real drone, give scout.camera.source (device, stream URL or GStreamer pipeline) and
# detector: model.
scout: {route: value-coverage, steps: 200, detector: oracle}
capture: {steps: 50, top_k: 5}
orbit: {radius_m: 1.2, azimuths: 6}
geofence: {margin_m: 20, max_alt_m: 40}
battery: {reserve_frac: 0.30, capacity_min: 20}
safety: {min_clearance_m: 0.5, link_loss_timeout_s: 10, command_retries: 3}
vehicles:
  # PX4 SITL's SIH quad has no gimbal: a camera fixed at 45 deg down, so that orbits
  # are flown at the radius it looks at the plant from (a nadir camera would see tops only)
  - {name: px4, role: both, backend: mavsdk, connection: "udpin://0.0.0.0:14540",
     camera_mount: fixed, mount_pitch_deg: -45}
policy: ../policies/demo.aqrpkg
output: ../runs/px4-sitl
