# ReFlow6D training config (docs/CONFIG.md). Every key is checked: an unknown key, a wrong type or a value out of
# range stops with exit code 2. Another file may start from this one with `base: reflow6d.yaml` (reflow6d_cpu.yaml).
# Numbers follow GDR-Net / GDRNPP and the ReFlow6D paper (../shared/REFERENCE.md).
# CPU runs: configs/reflow6d_cpu.yaml (bench/train_speed.py has the timings).
# Short runs: scale train.warmup_iters (absolute) with train.iterations.
model:
  backbone: resnet18        # resnet18 | resnet34 | timm:<name> (e.g. timm:convnext_base, needs timm)
  backbone_ckpt: ""         # optional torchvision/timm state-dict file (nothing is downloaded)
  head_channels: 256
  mode: refractive          # refractive | geometric (GDR-Net xyz-map baseline)
  use_flow: true            # ablation: false = no flow
  use_rho: true             # ablation: false = no rho
  pnp_coord2d: false        # add normalised 2D image coordinates to the Patch-PnP input
  n_regions: 64             # surface regions: head classes and the data loader's region targets
data:
  split: train_pbr
  input_res: 256            # maps are input_res / 4
  pad_scale: 1.5
  dzi_scale: 0.25
  dzi_shift: 0.25
  min_visib: 0.1
  color_jitter: 0.5         # probability
  bg_replace: 0.5           # probability of a new background composited through the GT matte
  bg_folder: ""             # folder of photos; empty = procedural backgrounds
  n_model_points: 3000
  cache: false
  num_workers: 0
  augment: true
loss:
  mask: 1.0
  flow: 1.0
  rho: 1.0
  region: 1.0
  xyz: 1.0                  # geometric baseline only
  rot: 1.0
  centroid: 1.0
  z: 1.0
  composite: 1.0
  no_composite: false       # ablation
  sym_step_deg: 10.0
train:
  iterations: 40000
  batch_size: 8
  lr: 1.0e-4
  weight_decay: 0.0
  warmup_iters: 1000
  warmup_factor: 0.001
  anneal_point: 0.72
  log_every: 10
  ckpt_every: 1000
  seed: 0
  device: auto
