# HAFE-DISK for hard light changes (issue 14, session 14): the second stage after configs/hafe_disk_nce.yaml.
# From its step 400 (checkpoints/hafe_disk_nce_s400, the hafe-disk shipped in session 13), the same loss
# (eq. 10 + descriptor InfoNCE, detection maps anchored to the start's) with every pair whose light change
# is sec. V-B's hard one (|alpha| >= 20 or |beta| >= 30 deg) three times per epoch (data.hard_light_repeat):
# about two thirds of the samples then change the light hard, against two fifths as the datasets list them.
# Development bodies only (procedural, Bennu, Itokawa, KW4 Alpha, Psyche; never Eros or 67P).
#   astrofeat train configs/hafe_disk_hard.yaml --out runs/hafe_disk_hard
name: hafe-disk-hard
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
  crop: 160
  val_crop: 512
  val_max: 16
  homography_pairs: true
  hard_light_repeat: 3
  workers: 1
  augment:
    min_edge: 256
    max_edge: 1024
    noise: 0.0
    gain: 1.2
    rotation_deg: 20.0
    projection: 0.20
train:
  init: checkpoints/hafe_disk_nce_s400   # step 400 of configs/hafe_disk_nce.yaml, the hafe-disk of session 13
  steps: 400
  batch: 4
  lr: 3.0e-5
  weight_decay: 1.0e-8
  grad_clip: 2.0
  seed: 0
  val_every: 400
  checkpoint_every: 50
  log_every: 10
runtime:
  device: cpu
  bf16: auto           # on only where the CPU has bf16 units (AMX, AVX512-BF16); emulated bf16 is ~7x slower
  channels_last: true
  threads: 1
