# One stand-in object for the longer accuracy run (bench/accuracy.py, docs/ACCURACY.md): the mug (no symmetry,
# so ADD, not ADD-S) on a table-top pose range, demo camera. Training mattes use fewer rho samples (noisier rho,
# same flow and mask) to fit the render in a CPU budget. Keys: docs/CONFIG.md.
name: single_object
camera: {width: 160, height: 120, fx: 150.0, fy: 150.0, cx: 79.5, cy: 59.5}
objects: [mug_0]
splits:
  train_pbr: {views: 1000, seed: 21}
  test: {views: 50, seed: 22}
scene:
  distance_mm: [420, 580]
  rotation: upright
  elevation_deg: [15, 55]
  objects_per_image: [1, 1]
  distractors: [0, 0]
  min_visible_fraction: 0.95
  screen_offset_mm: 100
render:
  ior: 1.5
  backgrounds: procedural
  rgb_samples: 16
  denoise: true
  rho_samples: 128
  code_subpixel: 4
  code_margin: 32
