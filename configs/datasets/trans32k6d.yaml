# Trans32K-6D look-alike: its camera and 10 household glass objects (procedural stand-ins unless models_dir
# and per-object `file:` are given). Keys: docs/CONFIG.md.
name: trans32k6d
camera: {width: 640, height: 480, fx: 568.0, fy: 568.0, cx: 320.0, cy: 240.0}
objects: [bottle_0, bottle_1, bottle_2, cup_0, cup_1, mug_0, mug_1, bowl_0, vase_0, ball_0]
models_dir: null
model_units: mm
splits:
  train_pbr: {views: 1000, seed: 11}
  test: {views: 200, seed: 12}
scene:
  distance_mm: [400, 800]
  rotation: uniform
  objects_per_image: [1, 2]
  distractors: [0, 1]
  min_visible_fraction: 0.9
  screen_offset_mm: 150
render:
  ior: 1.5
  backgrounds: procedural
  rgb_samples: 32
  denoise: true
  rho_samples: 16
  code_subpixel: 4
  code_margin: 64
