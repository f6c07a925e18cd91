# HAFE-R2D2 (R2D2-U, sec. III-A) with Table 5's optimised hyperparameters (result column).
# Paper training (sec. V-A): Adam lr 1e-3, batch 8 pairs of 224^2 crops, validation every 1500 steps,
# 24 000 steps (the ASHA budget r_max). Launch: astrofeat train configs/hafe_r2d2.yaml --out runs/hafe_r2d2
name: hafe-r2d2
model:
  name: hafe-r2d2
loss:
  name: r2d2
  config:
    alpha: 0.10          # repeatability weight (eq. 3)
    beta: 0.50           # peakiness share (eq. 3)
    kappa: 0.596         # AP threshold (eq. 6), warmed up over 1500 steps
    kappa_warmup_steps: 1500
    n_rep: 21            # cosim / peakiness patch size (eq. 4-5)
    r_pos: 1             # positive search radius, px
    r_neg: 19            # hard-negative distance, px
data:
  # Synthetic world (procedural bodies; never Eros or 67P). Replace with `datasets: [path, ...]`
  # to train on rendered or prepared pair datasets instead.
  render:
    pairs: 2000
    size: 512
    seed: 101
    body: procedural
    body_seeds: [1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15, 16]
    light: mix:same=0.3,easy=0.3,eq17=0.4
    split_val: 0.05
    workers: 2
  crop: 224
  val_max: 64
  homography_pairs: true
  workers: 2
  augment:
    min_edge: 256
    max_edge: 1024
    noise: 0.0           # lambda_n
    gain: 1.2            # lambda_g (not optimised in the paper)
    rotation_deg: 17.4   # lambda_r (eq. 14)
    projection: 0.701    # lambda_p (eq. 14)
train:
  steps: 24000
  batch: 8
  lr: 1.0e-3
  weight_decay: 1.0e-8
  seed: 0
  val_every: 1500
  checkpoint_every: 250
  grad_clip: 2.0        # our choice: usual norms 0.2-1.5; one spike of 8e4 wrecked an unclipped run (docs/training.md)
runtime:
  device: cpu
  bf16: auto
  channels_last: true
