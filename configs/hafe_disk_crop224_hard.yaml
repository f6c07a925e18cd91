# HAFE-DISK for light changes, third stage (issue 14, session 15): both second-stage changes together.
# From step 250 of configs/hafe_disk_crop224.yaml (checkpoints/hafe_disk_crop224_s250, the hafe-disk of
# session 14), the same loss (eq. 10 + descriptor InfoNCE, detection maps anchored to the start's) on 224²
# crops with every hard-light pair (sec. V-B: |alpha| >= 20 or |beta| >= 30 deg) three times per epoch.
# Development bodies only (procedural, Bennu, Itokawa, KW4 Alpha, Psyche; never Eros or 67P).
#   astrofeat train configs/hafe_disk_crop224_hard.yaml --out runs/hafe_disk_crop224_hard
name: hafe-disk-crop224-hard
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
    nce_weight: 1.0
    nce_temperature: 0.05
    nce_points: 256
    reinforce_weight: 1.0
    anchor_weight: 1000.0   # detection maps held near train.init's: eq. 10 alone moved them and lost the same-Sun pairs
data:
  datasets:
  - /work/data/train_proc16
  - /work/data/train_bennu
  - /work/data/train_itokawa
  - /work/data/train_kw4alpha
  - /work/data/train_psyche
  crop: 224
  hard_light_repeat: 3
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
  init: checkpoints/hafe_disk_crop224_s250   # step 250 of configs/hafe_disk_crop224.yaml, the hafe-disk of session 14
  steps: 300
  batch: 4
  lr: 3.0e-5
  weight_decay: 1.0e-8
  grad_clip: 2.0
  seed: 0
  val_every: 250
  checkpoint_every: 25
  keep_every: 50
  log_every: 10
runtime:
  device: cpu
  bf16: auto           # on only where the CPU has bf16 units (AMX, AVX512-BF16); emulated bf16 is ~7x slower
  channels_last: true
  threads: 1
