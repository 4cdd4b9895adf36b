# ReFlow6D for the ablation study on the CPU (issue 15, bench/ablation.py, docs/ACCURACY.md): the CPU recipe (input
# 128, head 128, ResNet-18, random init) for 3500 iterations, about 25 minutes a run on the 2-core machine from a
# pack; every variant and seed the same schedule. Checkpoints every 250 iterations: a killed run loses at most that.
base: reflow6d_cpu.yaml
train:
  iterations: 3500
  batch_size: 8
  lr: 3.0e-4
  warmup_iters: 300
  ckpt_every: 250
