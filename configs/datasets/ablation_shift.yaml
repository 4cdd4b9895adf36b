# The ablation study's environment-shift test split (issue 15): configs/ablation.yaml's objects, camera and poses
# distribution (another seed) in front of held-out photos (scikit-image's sample images, which bench/ablation.py
# writes to data/heldout_photos) that training, with its procedural backgrounds, never sees.
name: ablation_shift
camera: {width: 320, height: 240, fx: 284.0, fy: 284.0, cx: 160.0, cy: 120.0}
objects: [mug_0, bottle_0]
splits:
  test: {views: 200, seed: 33}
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
  backgrounds: dir
  backgrounds_dir: ../data/heldout_photos   # bench/ablation.py writes scikit-image's photos here
  rgb_samples: 16
  denoise: true
  rho_samples: 16
  code_subpixel: 4
  code_margin: 32
