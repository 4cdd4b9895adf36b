# Small and fast: two objects, 160x120, a few views. Used by `make demo` and the tests. Keys: docs/CONFIG.md.
name: demo
camera: {width: 160, height: 120, fx: 150.0, fy: 150.0, cx: 79.5, cy: 59.5}
objects: [bottle_0, mug_0]
splits:
  train_pbr: {views: 48, seed: 1}
  test: {views: 8, seed: 2}
scene:
  distance_mm: [450, 550]
  rotation: upright
  elevation_deg: [20, 50]
  objects_per_image: [1, 1]
  distractors: [0, 0]
  min_visible_fraction: 0.95
  screen_offset_mm: 100
render:
  ior: 1.5
  backgrounds: procedural
  rgb_samples: 16
  denoise: true
  rho_samples: 1024
  code_subpixel: 4
  code_margin: 32
