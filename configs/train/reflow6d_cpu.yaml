# ReFlow6D for CPU runs (make demo, bench/accuracy.py): input 128, head 128 channels, short warm-up, checkpoints
# every 500 iterations; everything else as reflow6d.yaml (bench/train_speed.py has the timings).
base: reflow6d.yaml
model:
  head_channels: 128        # 256 in the paper
data:
  input_res: 128            # maps are input_res / 4
train:
  warmup_iters: 100
  ckpt_every: 500
