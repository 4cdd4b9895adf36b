# ReFlow6D training config (docs/CONFIG.md). Every key is checked: an unknown key, a wrong type or a value out of
# range stops with exit code 2. Another file may start from this one with `base: reflow6d.yaml` (reflow6d_cpu.yaml).
# Numbers follow GDR-Net / GDRNPP and the ReFlow6D paper (../shared/REFERENCE.md).
# CPU runs: configs/train/reflow6d_cpu.yaml (bench/train_speed.py has the timings).
# Short runs: scale train.warmup_iters (absolute) with train.iterations.
model:
  backbone: resnet18        # resnet18 | resnet34 | timm:<name> (e.g. timm:convnext_base, needs timm)
  backbone_ckpt: ""         # optional torchvision/timm state-dict file (nothing is downloaded)
  pretrained: false         # true: ImageNet weights from the local cache (Hugging Face / torch hub); no download
  head_channels: 256
  mode: refractive          # refractive | geometric (GDR-Net xyz-map baseline)
  use_flow: true            # ablation: false = no flow
  use_rho: true             # ablation: false = no rho
  class_aware: true         # per-object mask / flow / rho / region (xyz) outputs, as GDRNPP
  pnp_coord2d: auto         # 2D image coordinates into Patch-PnP; auto: geometric yes (GDRNPP), refractive no
  pnp_mask: auto            # the mask into Patch-PnP; auto: refractive yes (ReFlow6D), geometric no (GDRNPP)
  n_regions: 64             # surface regions: head classes and the data loader's region targets
  pnp_flow: tanh            # flow into Patch-PnP bounded: tanh(flow / (map / 8)); raw: output-map pixels
data:
  split: train_pbr
  input_res: 256            # maps are input_res / 4
  pad_scale: 1.5
  dzi_scale: 0.25
  dzi_shift: 0.25
  bbox_type: amodal_clip    # training crops: amodal bbox_obj clipped to the image (GDRNPP); amodal | visib
  min_visib: 0.3            # GDRNPP FILTER_VISIB_THR: instances with visib_fract <= 0.3 are skipped
  color_jitter: 0.0         # GDRNPP's colour sequence (p 0.8 there; kornia ops); 0: the authors' (docs/ACCURACY.md)
  bg_replace: 0.0           # a new background through the GT matte (GDRNPP: 0.5); 0: the authors' (docs/ACCURACY.md)
  bg_folder: ""             # folder of photos; empty = procedural backgrounds
  n_model_points: 3000
  cache: false
  num_workers: 0
  augment: true
loss:
  mask: 1.0
  flow: 1.0
  flow_unit: map            # the flow term in fractions of the map side (px: output-map pixels; docs/ACCURACY.md)
  rho: 1.0
  region: 1.0
  xyz: 1.0                  # geometric baseline only
  rot: 1.0
  centroid: 1.0
  z: 1.0
  composite: 1.0
  no_composite: false       # ablation
  max_sym_disc_step: 0.01   # continuous symmetries sampled as GDR-Net (bop_toolkit: fraction of the diameter)
train:
  iterations: 40000
  batch_size: 8
  lr: 8.0e-4                # Ranger, as the reference configs (the paper's text says 1e-4)
  weight_decay: 0.01
  warmup_iters: 1000
  warmup_factor: 0.001
  anneal_point: 0.72
  log_every: 10
  ckpt_every: 1000
  seed: 0
  device: auto
  amp: none                 # none | bf16: forward pass under bf16 autocast (CUDA; docs/MODEL.md)
  channels_last: true       # NHWC convolutions
