# wocfd against a simulated cell whose robot is an ITRI 7A6 under RAS (docs/itri7a6.md).
# Start the cell first (one process, foreground; it prints the camera stream URL):
#   wocfd sim-cell itri7a6 --scene paper-table2 --host 127.0.0.7 --port 4000
# then:  wocfd calibrate --config examples/itri7a6-sim-cell.yaml --json
# Same format as /etc/wocfd/wocfd.yaml (systemd/wocfd.yaml is the commented reference).

robot:
  driver: itri7a6
  url: socket://127.0.0.7:4000  # a real cell: socket://<RAS PC>:<port>, /dev/ttyUSB0 or rfc2217://...
  client_ip: auto               # the IP the queries carry; auto works for socket:// URLs
  line_speed_mm_s: 100.0        # the fastest MOVL the driver sends (conservative on a real robot)
  ptp_speed_percent: 5.0
  timeout_s: 1.0
  # The command table; these are the defaults (docs/itri7a6.md says where they come from):
  dialect:
    get_pose: "NETS_GETPOS {ip}"
    get_joints: "NETS_GETDEG {ip}"
    euler: xyz
    angle_unit: deg

camera:
  driver: stream
  url: http://127.0.0.7:8080/stream.mjpg   # the URL `wocfd sim-cell` prints

work_objects:
  - id: 1
    name: paper-table2
    nominal: {xyz: [492.0, 70.0, 90.0], rpy_deg: [180.0, 0.0, -36.0]}
    points:
      origin:   [0.0, 0.0, 0.0]
      x_axis:   [136.0, 0.0, 0.0]
      xy_plane: [191.688, 133.256, 0.0]
    standoff_mm: 250.0

safety:
  envelope_min_mm: [-1000.0, -1000.0, 0.0]
  envelope_max_mm: [1000.0, 1000.0, 1200.0]
  max_step_mm: 350.0
  max_speed_mm_s: 250.0
  max_state_age_s: 0.5

server:
  bind: 127.0.0.1
  port: 5020

state_dir: /tmp/wocfd-itri7a6-sim-cell
