# /etc/wocfd/wocfd.yaml: the wocfd daemon's configuration (reference: docs/config.md).
# Check it with `wocfd check-config /etc/wocfd/wocfd.yaml`, apply it with
# `systemctl reload wocfd` (a file with errors is rejected and the running one stays).
# Units: millimetres; angles in degrees in this file (keys ending in _deg).

# The robot plugin (entry point group wocfd.robots); every other key is an option of that
# plugin's constructor, checked against its type. `wocfd check-config` lists what it accepts.
robot:
  driver: ur_rtde
  host: 192.168.1.10

# The camera plugin (entry point group wocfd.cameras), the same way.
camera:
  driver: v4l2
  device: /dev/v4l/by-id/usb-Camera_Maker_Camera-video-index0

# The work objects a controller may ask for by number (CAL,1 / POSE,1).
work_objects:
  - id: 1                       # 1..9999, the number on the command port
    name: fixture-a             # for logs and the audit record
    # Where the part nominally is in the robot base frame (CAD / fixture drawing):
    # xyz in mm, R = Rz(yaw) * Ry(pitch) * Rx(roll) with rpy_deg = [roll, pitch, yaw].
    nominal: {xyz: [490.0, 70.0, 90.0], rpy_deg: [180.0, 0.0, -36.0]}
    # The designated points in the work-object frame (mm). The three frame points:
    # the origin, a point on +X, and a point in the XY plane on the +Y side.
    # A point is [x, y, z] or {name: ..., xyz: [x, y, z]}.
    points:
      origin:   [0.0, 0.0, 0.0]
      x_axis:   [180.0, 0.0, 0.0]
      xy_plane: [0.0, 120.0, 0.0]
    # More points for a least-squares fit (name: [x, y, z]); optional.
    extra_points: {}
    #  far-corner: [180.0, 120.0, 0.0]
    # A base_T_flange from which the origin is in view; optional (default: the
    # robot's pose when the calibration starts, or standoff_mm above the nominal origin).
    # search_pose: {xyz: [450.0, 0.0, 450.0], rpy_deg: [180.0, 0.0, 0.0]}
    standoff_mm: 250.0          # camera-to-part distance used to place the search pose

# Calibration tuning (wocfd.calibration.model.CalibrationParams); the defaults are measured.
calibration:
  method: improved              # or 'paper' for the paper's literal procedure
  # orientation_step_mm: 20.0
  # vtcp_rotation_deg: 90.0
  # second_view_tilt_deg: 45.0
  # servo_tolerance_px: 1.0
  # max_servo_moves: 8
  # max_correction_mm: 25.0
  # speed_mm_s: 100.0           # calibration moves; default: the safety limit
  # speed_deg_s: 30.0

# The motion gate every move passes (wocfd.safety.SafetyLimits). Set the envelope to the
# free space above the fixture: a target outside it is refused before the robot moves.
safety:
  envelope_min_mm: [-1000.0, -1000.0, 0.0]
  envelope_max_mm: [1000.0, 1000.0, 1200.0]
  max_step_mm: 350.0            # the longest single move
  max_step_deg: 120.0           # the largest single rotation
  max_speed_mm_s: 250.0
  max_speed_deg_s: 60.0
  max_state_age_s: 0.5          # never plan a move from older robot state

# The TCP command port (docs/protocol.md).
server:
  bind: 127.0.0.1               # 0.0.0.0 to listen on every interface
  port: 5020
  # Client networks that may connect; others are refused and logged. Restrict the unit's
  # IPAddressAllow= to the same networks (docs/install.md).
  allow: [127.0.0.0/8, "::1/128"]
  #  - 192.168.1.0/24           # the cell network with the robot controller and PLC
  terminator: CRLF              # reply line ending: CRLF, CR (Keyence-style PLCs, FANUC) or LF (UR)
  max_clients: 16

# The Modbus/TCP face for a PLC (docs/plc.md); off unless this section is present. Its clients
# must be in server.allow. Port 502 needs CAP_NET_BIND_SERVICE (a drop-in: docs/plc.md).
#plc:
#  bind: 192.168.1.5
#  port: 502
#  unit: 1

# The OPC UA face for MES/SCADA (docs/opcua.md; pip install 'wocfd[opcua]'); off unless present.
# users: name -> hash from `python -m wocfd.faces --hash-password`; only they may call methods.
#opcua:
#  bind: 10.0.0.5
#  port: 4840
#  users:
#    mes: "pbkdf2_sha256$200000$..."

# VERIFY: the re-measured frame passes when it is this close to the stored one.
verify:
  position_tolerance_mm: 0.5
  angle_tolerance_deg: 0.1
  timeout_s: 300.0              # when VERIFY names no timeout

# Audit records (state_dir/audit): every image, pose and step of a run.
audit:
  keep_runs: 200                # the newest runs kept
  keep_days: 0                  # delete records older than this (0: no age limit)
  images: true                  # false: poses and steps only

# The web page, HTTP API and /metrics (docs/http.md); server.allow applies to it too.
web:
  enabled: true
  bind: 127.0.0.1               # a non-loopback address needs a token while actions are on
  port: 8020
  # token: change-me-0123456789  # enables CAL/VERIFY/ABORT on the page; without it: read-only
  actions: true
  hosts: []                     # names besides localhost and the address (e.g. the cell's DNS
                                # name); a request for any other Host is refused

state_dir: /var/lib/wocfd       # results, history, camera calibrations, audit records
log_level: info                 # debug, info, warning or error
