# TOD (KeyPose) camera and its 15 object names (configs/datasets/tod.yaml, its base), on a table: glass objects and
# opaque distractors dropped and settled by physics, under a sky and area lights, seen from cameras on a shell
# (docs/SCENES.md). Each glass instance's matte is rendered alone in the calibration setup, as in tod.yaml.
# Keys: docs/CONFIG.md; this file lists what differs from its base.
base: tod.yaml
name: tod_tabletop
splits:
  train_pbr: {views: 1000, seed: 21}
  test: {views: 200, seed: 22}
scene:
  kind: tabletop
  distance_mm: [450, 800]        # camera to the glass objects' centre
  rotation: uniform              # the drop decides the pose
  roll_deg: [-10, 10]
  objects_per_image: [3, 3]
  distractors: [3, 3]
  min_visible_fraction: 0.5      # of each glass object's surface samples, in the image and unhidden
  table_half_mm: 600
  drop_area_mm: 260
render:
  rgb_samples: 8                 # whole-frame glass scenes: 8 samples and the fast denoiser (docs/SCENES.md)
  denoise_quality: fast
