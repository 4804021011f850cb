# A cell whose robot program moves (docs/program.md), against the simulated robot program:
#
#   python -m wocfd.sim.robot_program --convention ABB --scene paper-table2 \
#       --time-scale 10
#   wocfd serve --config examples/program-sim-cell.yaml
#
# The simulated program serves the camera view on 127.0.0.1:8080, connects to the
# robot-program port 5021 below, says HELLO,ABB, starts CAL,1 on the command port 5020 and
# answers NEXT/MOVE until DONE, then reads FRAME,1,ABB. The work object is the scene's
# *nominal* knowledge (paper-table2: the paper's Table II part).

robot:
  driver: program
  port: 5021                # the robot program connects here
  bind: 127.0.0.1           # a real robot: the cell PC's address on the robot network
  terminator: CRLF          # FANUC KAREL: CR; URScript: LF
  hold_s: 0.2               # a NEXT waits at most this long, then WAIT
  request_timeout_s: 5.0
  move_timeout_s: 60.0

camera:
  driver: stream
  url: http://127.0.0.1:8080/stream.mjpg   # the simulated program prints this on start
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

state_dir: /tmp/wocfd-program-cell
log_level: info
