name: hafe-r2d2
model:
  name: hafe-r2d2
  config:
    descriptor_dim: 128
    unet_out: 128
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
  name: r2d2
  config:
    alpha: 0.1
    beta: 0.5
    kappa: 0.596
    kappa_warmup_steps: 1500
    n_rep: 21
    r_pos: 1
    r_neg: 19
    neg_ring_width: 1
    query_ratio: 0.015625
    distractor_ratio: 0.015625
    nq: 20
    ap_chunk_elements: 524288
data:
  datasets:
  - /work/data/train_proc16
  - /work/data/train_bennu
  - /work/data/train_itokawa
  val_datasets: []
  render: null
  crop: 160
  val_crop: 0
  val_max: 64
  homography_pairs: true
  workers: 0
  augment:
    min_edge: 256
    max_edge: 1024
    pyramid_k: 1.189207115002721
    flip: true
    noise: 0.0
    gain: 1.2
    rotation_deg: 17.4
    projection: 0.701
    student_gain: 1.0
    student_noise: 0.0
train:
  steps: 3000
  batch: 8
  lr: 0.001
  weight_decay: 1.0e-08
  seed: 0
  val_every: 50
  checkpoint_every: 25
  log_every: 10
  max_nonfinite: 50
  grad_clip: 2.0
  init: runs/hafe_r2d2_spike/best
runtime:
  device: cpu
  bf16: auto
  channels_last: true
  threads: 1
  progress: false
distill:
  teacher: ''
