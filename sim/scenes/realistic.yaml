# A version-2 scene: the default cell (sim/scenes/default.yaml) with the imperfections of a real
# one at the levels of the realistic benchmark (docs/benchmarks.md): a calibrated industrial arm,
# a machined part with clutter, shop lighting. docs/scenes.md explains every key.
wocfd_scene: 2
seed: 42

camera:
  resolution: [1280, 720]
  fx: 1000.0
  fy: 1000.0
  cx: 640.0
  cy: 360.0
  k1: -0.08                    # OpenCV's lens model: radial k1, k2, tangential p1, p2
  k2: 0.02
  p1: 0.0005
  p2: -0.0003
  flange_T_camera: {xyz: [-70.0, 0.0, 40.0], rpy_deg: [0.0, 16.0, 0.0]}
  blur_px: 0.8
  grey_noise: 2.5
  focus_mm: 260.0              # fixed-focus lens: sharp at 260 mm ...
  blur_per_mm_defocus: 0.02    # ... and 0.02 px more blur sigma per mm away from it
  drift_per_run: {xyz_mm: 0.02, rpy_deg: 0.01}

robot:
  model: itri-7a6
  start: {xyz: [450.0, 0.0, 400.0], rpy_deg: [180.0, 0.0, 0.0]}
  kinematic_error: {length_sigma_mm: 0.05, angle_sigma_deg: 0.01}
  settle_vibration: {amplitude_mm: 0.1, frequency_hz: 8.0, decay_s: 0.08}

lighting:
  gain: [0.75, 1.15]
  offset: [-15.0, 15.0]
  gradient: 0.25
  vignetting: 0.2
  specular: {count: 3, radius_px: 40.0, level: 50.0}

work_object:
  base_T_wobj: {xyz: [497.105, 65.8, 88.004], rpy_deg: [180.0, 0.0, -38.86]}
  features:
    origin:   [0.0, 0.0, 0.0]
    x_axis:   [180.0, 0.0, 0.0]
    xy_plane: [0.0, 120.0, 0.0]
  background: {texture: machined, contrast: 0.06}
  clutter: {corners: 3, lookalikes: 1, holes: 4, edges: 3, text: 2, min_distance_mm: 45.0}
  feature_style: {vertex_radius_mm: 0.2, height_mm: 0.1}

nominal:
  base_T_wobj: {xyz: [490.0, 70.0, 90.0], rpy_deg: [180.0, 0.0, -36.0]}
  designated_points: {origin: origin, x_axis: x_axis, xy_plane: xy_plane}
