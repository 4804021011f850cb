# A simulated UR cell on loopback, in the daemon's config format (reference: docs/config.md).
#
#   wocfd sim-cell ur --scene paper-table2 --host 127.0.0.5 --time-scale 10
#   wocfd calibrate --config examples/ur-sim-cell.yaml --json
#
# The robot is driven through the real ur_rtde library against the UR controller emulator
# (docs/ur.md); the camera reads the cell's MJPEG stream through OpenCV. The work object below
# is the scene's *nominal* knowledge (paper-table2: the paper's Table II part); the truth stays
# inside the simulator. With another scene, copy its `nominal` block here.

robot:
  driver: ur_rtde
  host: 127.0.0.5               # the sim cell's --host
  mode: remote_control          # the driver uploads ur_rtde's control script
  acceleration_mm_s2: 500.0

camera:
  driver: stream
  url: http://127.0.0.5:8080/stream.mjpg   # the sim cell prints this on start
  latency_s: 0.2

work_objects:
  - id: 1
    name: paper-table2
    nominal: {xyz: [492.0, 70.0, 90.0], rpy_deg: [180.0, 0.0, -36.0]}
    points:
      origin:   [0.0, 0.0, 0.0]
      x_axis:   [136.0, 0.0, 0.0]
      xy_plane: [191.688, 133.256, 0.0]
    standoff_mm: 250.0

calibration:
  method: improved

# The free space above the fixture; the scene's robot starts at (450, 0, 400) mm. The second
# view swings the flange about 250 mm (a 45 deg tilt about a point 300 mm below the camera).
safety:
  envelope_min_mm: [100.0, -450.0, 100.0]
  envelope_max_mm: [850.0, 450.0, 750.0]
  max_step_mm: 350.0
  max_step_deg: 120.0
  max_speed_mm_s: 250.0
  max_speed_deg_s: 60.0
  max_state_age_s: 0.5

server:
  bind: 127.0.0.1
  port: 5020

state_dir: /tmp/wocfd-sim-cell  # results and audit records of the simulated cell
log_level: info
