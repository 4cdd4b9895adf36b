# TOD (KeyPose) camera and its 15 object names, on a table: glass objects and opaque distractors dropped and
# settled by physics, under a sky and area lights, seen from cameras on a shell (docs/SCENES.md). Each glass
# instance's matte is rendered alone in the calibration setup, as in configs/tod.yaml. Keys: docs/CONFIG.md.
name: tod_tabletop
camera: {width: 1280, height: 720, fx: 675.617, fy: 675.617, cx: 632.118, cy: 338.285}
objects: [ball_0, bottle_0, bottle_1, bottle_2, cup_0, cup_1, mug_0, mug_1, mug_2, mug_3, mug_4, mug_5, mug_6,
          heart_0, tree_0]
models_dir: null
model_units: mm
splits:
  train_pbr: {views: 1000, seed: 21}
  test: {views: 200, seed: 22}
scene:
  kind: tabletop
  distance_mm: [450, 800]        # camera to the glass objects' centre
  elevation_deg: [25, 65]        # above the table
  roll_deg: [-10, 10]
  objects_per_image: [3, 3]
  distractors: [3, 3]
  min_visible_fraction: 0.5      # of each glass object's surface samples, in the image and unhidden
  table_half_mm: 600
  drop_area_mm: 260
  screen_offset_mm: 150          # each matte's screen: this far behind the farthest glass object
render:
  ior: 1.5
  rgb_samples: 8                 # whole-frame glass scenes: 8 samples and the fast denoiser (docs/SCENES.md)
  denoise: true
  denoise_quality: fast
  rho_samples: 16
  code_subpixel: 4
  code_margin: 64
