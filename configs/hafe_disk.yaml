# HAFE-DISK (DISK, sec. III-A) with Table 4's optimised hyperparameters (result column).
# Paper training (sec. V-A): Adam lr 1e-3, batch 8 pairs of 224^2 crops, validation every 1500 steps,
# 24 000 steps. Launch: astrofeat train configs/hafe_disk.yaml --out runs/hafe_disk
name: hafe-disk
model:
  name: hafe-disk
loss:
  name: disk
  config:
    rho_tp: 1.0
    rho_fp: 0.0154       # false-match penalty (eq. 12)
    h: 8                 # sampling cell size (eq. 8)
    theta_M: 20.0        # descriptor-distance scale (eq. 9)
    epsilon: 3.82        # correct-match distance, px
    lambda_kp: 0.001     # keypoint regulariser weight (eq. 10-11), original DISK's value
    penalty_ramp_steps: 1500   # our choice: ease the penalties in like kappa's warm-up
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
    rotation_deg: 20.0   # lambda_r (eq. 14)
    projection: 0.20     # lambda_p (eq. 14)
train:
  steps: 24000
  batch: 8
  lr: 1.0e-3
  weight_decay: 1.0e-8
  seed: 0
  val_every: 1500
  checkpoint_every: 250
runtime:
  device: cpu
  bf16: auto
  channels_last: true
