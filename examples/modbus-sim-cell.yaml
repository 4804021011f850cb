# wocfd against a simulated cell whose robot is a Modbus/TCP controller (docs/modbus.md).
# Start the cell first (one process, foreground; it prints the camera stream URL):
#   wocfd sim-cell modbus --scene paper-table2 --host 127.0.0.6 --port 1502
# then:  wocfd calibrate --config examples/modbus-sim-cell.yaml --json
# Same format as /etc/wocfd/wocfd.yaml (systemd/wocfd.yaml is the commented reference).

robot:
  driver: modbus
  host: 127.0.0.6               # the emulated PLC; on a real cell: the PLC's address
  port: 1502                    # 502 on a real PLC
  device_id: 1
  encoding: float32             # must match the controller: float32 | int16
  word_order: big               # big = ABCD, little = CDAB
  byte_order: big
  rotation: xyz                 # rx, ry, rz: R = Rz(rz) Ry(ry) Rx(rx), degrees
  timeout_s: 0.5
  heartbeat_timeout_s: 1.0

camera:
  driver: stream
  url: http://127.0.0.6:8080/stream.mjpg   # the URL `wocfd sim-cell` prints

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

state_dir: /tmp/wocfd-modbus-sim-cell
