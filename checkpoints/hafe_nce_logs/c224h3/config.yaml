name: hafe-disk-crop224-hard
model:
  name: hafe-disk
  config:
    descriptor_dim: 128
    down:
    - 16
    - 32
    - 64
    - 64
    - 64
    up:
    - 64
    - 64
    - 64
    kernel_size: 5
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
    anchor_weight: 1000.0
data:
  datasets:
  - /work/data/train_proc16
  - /work/data/train_bennu
  - /work/data/train_itokawa
  - /work/data/train_kw4alpha
  - /work/data/train_psyche
  val_datasets: []
  render: null
  crop: 224
  val_crop: 512
  val_max: 16
  homography_pairs: true
  hard_light_repeat: 3
  workers: 1
  augment:
    min_edge: 256
    max_edge: 1024
    pyramid_k: 1.189207115002721
    flip: true
    noise: 0.0
    gain: 1.2
    rotation_deg: 20.0
    projection: 0.2
    student_gain: 1.0
    student_noise: 0.0
train:
  steps: 300
  batch: 4
  lr: 3.0e-05
  weight_decay: 1.0e-08
  seed: 0
  val_every: 250
  checkpoint_every: 25
  keep_every: 50
  log_every: 10
  max_nonfinite: 50
  grad_clip: 2.0
  init: checkpoints/hafe_disk_crop224_s250
  lr_schedule: constant
  lr_final: 0.0
  warmup: 0
runtime:
  device: cpu
  bf16: auto
  channels_last: true
  threads: 1
  progress: false
distill:
  teacher: ''
  bank: ''
