# HAFE-DISK fine-tuned from the pretrained peer disk-orig (DISK's MegaDepth 'depth' weights; issue 14).
# The paper's DISK loss with Table 4's values; a small learning rate and no penalty ramp, since the
# start already detects and describes (DISK was trained with both penalties on). Development bodies only
# (procedural, Bennu, Itokawa, KW4 Alpha, Psyche; never Eros or 67P); validation on whole 512^2 images.
# Render the data first (checkpoints/README.md), then:
#   astrofeat train configs/hafe_disk_ft.yaml --out runs/hafe_disk_ft
name: hafe-disk-ft
model:
  name: hafe-disk
loss:
  name: disk
  config:
    rho_tp: 1.0
    rho_fp: 0.0154
    h: 8
    theta_M: 20.0
    epsilon: 3.82
    lambda_kp: 0.001
    penalty_ramp_steps: 0
data:
  datasets:
  - /work/data/train_proc16
  - /work/data/train_bennu
  - /work/data/train_itokawa
  - /work/data/train_kw4alpha
  - /work/data/train_psyche
  crop: 160
  val_crop: 512
  val_max: 16
  homography_pairs: true
  workers: 1
  augment:
    min_edge: 256
    max_edge: 1024
    noise: 0.0
    gain: 1.2
    rotation_deg: 20.0
    projection: 0.20
train:
  init: disk-orig
  steps: 6000
  batch: 4
  lr: 3.0e-5
  weight_decay: 1.0e-8
  grad_clip: 2.0
  seed: 0
  val_every: 100
  checkpoint_every: 25
  log_every: 10
runtime:
  device: cpu
  bf16: auto           # on only where the CPU has bf16 units (AMX, AVX512-BF16); emulated bf16 is ~7x slower
  channels_last: true
  threads: 1
