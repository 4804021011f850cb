# The default scene of `wocfd calibrate --sim` and of the sim plugins: the example of the
# scene-file reference (docs/scenes.md, format 1), seed 42, with the robot starting 50 mm lower
# (z 400 instead of 450): from 450 the x-axis point's view is outside the 7A6's reach.
wocfd_scene: 1                 # required, schema version
seed: 42                       # every random draw (noise, repeatability) comes from this seed

camera:                        # HIDDEN TRUTH: calibration code never reads this block
  resolution: [1280, 720]      # px
  fx: 1000.0                   # px
  fy: 1000.0
  cx: 640.0                    # principal point, px (default: image centre)
  cy: 360.0
  k1: 0.0                      # radial distortion, normalised coordinates (default 0)
  flange_T_camera: {xyz: [-70.0, 0.0, 40.0], rpy_deg: [0.0, 16.0, 0.0]}
  blur_px: 1.0                 # Gaussian point-spread sigma, px (default 1.0)
  grey_noise: 2.0              # additive Gaussian grey-level noise sigma, 0..255 scale (default 2.0)

robot:
  model: itri-7a6              # 'itri-7a6' (DH of the paper's Table I, joint limits enforced) or 'free'
  start: {xyz: [450.0, 0.0, 400.0], rpy_deg: [180.0, 0.0, 0.0]}   # base_T_flange at power-on
  repeatability_mm: 0.02       # sigma per axis of where the flange really stops (default 0.02)
  repeatability_deg: 0.001     # sigma per axis of the flange orientation (default 0.001)
  speed_mm_s: 250.0            # linear speed used for motion time (default 250)
  speed_deg_s: 60.0            # rotational speed (default 60)
  accel_mm_s2: 1200.0          # (default 1200)
  settle_s: 0.2                # added after every stop before an image is taken (default 0.2)

work_object:
  base_T_wobj: {xyz: [497.105, 65.8, 88.004], rpy_deg: [180.0, 0.0, -38.86]}   # HIDDEN TRUTH
  features:                    # every cusp drawn on the part, in the work-object frame, mm
    origin:   [0.0, 0.0, 0.0]
    x_axis:   [180.0, 0.0, 0.0]
    xy_plane: [0.0, 120.0, 0.0]
  # optional: extra features used as additional designated points or as distractors
  #  p4: [180.0, 120.0, 0.0]

nominal:                       # what the integrator knows, as it would be written in wocfd.yaml
  base_T_wobj: {xyz: [490.0, 70.0, 90.0], rpy_deg: [180.0, 0.0, -36.0]}
  designated_points:           # names from work_object.features; the first three define the frame:
    origin: origin             # origin, a point on +X, a point in the XY plane (+Y side)
    x_axis: x_axis
    xy_plane: xy_plane
  extra_points: []             # more feature names, used for the least-squares fit
