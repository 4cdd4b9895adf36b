# Trans32K-6D's camera and 10 household glass objects on a table (docs/SCENES.md); otherwise as
# configs/trans32k6d.yaml. Keys: docs/CONFIG.md.
name: trans32k6d_tabletop
camera: {width: 640, height: 480, fx: 568.0, fy: 568.0, cx: 320.0, cy: 240.0}
objects: [bottle_0, bottle_1, bottle_2, cup_0, cup_1, mug_0, mug_1, bowl_0, vase_0, ball_0]
models_dir: null
model_units: mm
splits:
  train_pbr: {views: 1000, seed: 31}
  test: {views: 200, seed: 32}
scene:
  kind: tabletop
  distance_mm: [500, 900]
  elevation_deg: [20, 60]
  roll_deg: [-10, 10]
  objects_per_image: [2, 3]
  distractors: [1, 3]
  min_visible_fraction: 0.5
  table_half_mm: 600
  drop_area_mm: 260
  screen_offset_mm: 150
render:
  ior: 1.5
  rgb_samples: 8                 # whole-frame glass scenes: 8 samples and the fast denoiser (docs/SCENES.md)
  denoise: true
  denoise_quality: fast
  rho_samples: 16
  code_subpixel: 4
  code_margin: 64
