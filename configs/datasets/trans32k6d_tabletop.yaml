# Trans32K-6D's camera and 10 household glass objects on a table (docs/SCENES.md); otherwise as its base,
# configs/datasets/trans32k6d.yaml. Keys: docs/CONFIG.md; this file lists what differs from its base.
base: trans32k6d.yaml
name: trans32k6d_tabletop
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
render:
  rgb_samples: 8                 # whole-frame glass scenes: 8 samples and the fast denoiser (docs/SCENES.md)
  denoise_quality: fast
