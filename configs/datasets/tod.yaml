# TOD (KeyPose) look-alike: its camera and its 15 object names. Objects are procedural stand-ins unless
# models_dir points at the TOD meshes (then give each object `file:` and set model_units). Keys: docs/CONFIG.md.
name: tod
camera: {width: 1280, height: 720, fx: 675.617, fy: 675.617, cx: 632.118, cy: 338.285}
objects: [ball_0, bottle_0, bottle_1, bottle_2, cup_0, cup_1, mug_0, mug_1, mug_2, mug_3, mug_4, mug_5, mug_6,
          heart_0, tree_0]
models_dir: null
model_units: mm
splits:
  train_pbr: {views: 1000, seed: 1}
  test: {views: 200, seed: 2}
scene:
  distance_mm: [350, 600]
  rotation: upright
  elevation_deg: [25, 65]
  objects_per_image: [1, 1]
  distractors: [0, 0]
  min_visible_fraction: 0.95
  screen_offset_mm: 150
  screen_depth_mm: null
render:
  ior: 1.5
  backgrounds: procedural
  backgrounds_dir: null
  rgb_samples: 32
  denoise: true
  rho_samples: 16
  code_subpixel: 4
  code_margin: 64
  light_count: [1, 3]
  world_strength: [0.2, 1.0]
