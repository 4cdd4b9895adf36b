# The ablation study's data (issue 15, bench/ablation.py, docs/ACCURACY.md): two TOD stand-ins, the mug (no
# symmetry) and a bottle (symmetric about its axis), at Trans32K-6D's camera scaled by 1/2 (320x240, f = 284),
# where both span 80-130 px; procedural backgrounds. configs/ablation_shift.yaml renders the environment-shift test
# split in front of held-out photos. Keys: docs/CONFIG.md.
name: ablation
camera: {width: 320, height: 240, fx: 284.0, fy: 284.0, cx: 160.0, cy: 120.0}
objects: [mug_0, bottle_0]
splits:
  train_pbr: {views: 1600, seed: 31}
  test: {views: 200, seed: 32}
scene:
  distance_mm: [260, 360]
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
  rho_samples: 16
  code_subpixel: 4
  code_margin: 32
