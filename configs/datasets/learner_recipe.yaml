# The learner-recipe study (issue 31, bench/learner_recipe.py, docs/ACCURACY.md): the single-object data of
# configs/single_object.yaml (same mug, camera, pose range and training seed) with 200 held-out test views (one pose
# is 0.5 points). Keys: docs/CONFIG.md.
name: learner_recipe
camera: {width: 160, height: 120, fx: 150.0, fy: 150.0, cx: 79.5, cy: 59.5}
objects: [mug_0]
splits:
  train_pbr: {views: 1000, seed: 21}
  test: {views: 200, seed: 22}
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
