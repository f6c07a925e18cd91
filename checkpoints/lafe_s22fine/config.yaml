name: lafe-ft-nce-bank
model:
  name: lafe
  config:
    backbone: mn3
    desc_se: false
    descriptor_dim: 128
    desc_channels: 128
    desc_expansion: 3
    desc_kernel: 3
    desc_activation: hardswish
    stem: s4dw
    stem_channels: 48
    det_head: conv
    det_expansion: 3
    desc_context: false
    fine: true
    fine_width: 32
    desc_blur: 0.0
    input_norm: lit_mean
    input_norm_level: 0.5
    input_norm_floor: 0.05
loss:
  name: distill
  config:
    w1_init: 0.0
    w2_init: 0.0
    detection_target: cell
    descriptor_target: peak
    descriptor_sampling: bilinear
    descriptor_cells: held
    descriptor_loss: infonce
    temperature: 0.1
    descriptor_negatives: image
    presence: logodds
    location: odds
    location_top: 1.0
    cell: 0
    scale_views: 0.4
    scale_weight: 2.0
    scale_detection: false
    scale_target: teacher
    shift_views: 0
    descriptor_jitter: 0.0
    pair_weight: 0.0
    pair_target: teacher
    pair_detection: false
    shift_consistency: 1.0
    shift_consistency_px: 7
data:
  datasets:
  - /work/data/train_proc16
  - /work/data/train_bennu
  - /work/data/train_itokawa
  - /work/data/train_kw4alpha
  - /work/data/train_psyche
  val_datasets: []
  render: null
  crop: 320
  val_crop: 512
  val_max: 16
  homography_pairs: true
  hard_light_repeat: 1
  workers: 1
  augment:
    min_edge: 256
    max_edge: 1024
    pyramid_k: 1.189207115002721
    flip: true
    noise: 0.0
    gain: 1.2
    rotation_deg: 17.4
    projection: 0.701
    student_gain: 1.29
    student_noise: 0.0067
    student_gamma: 1.0
train:
  steps: 1000
  batch: 8
  lr: 0.0003
  weight_decay: 1.78e-09
  seed: 0
  val_every: 250
  checkpoint_every: 100
  keep_every: 0
  log_every: 10
  max_nonfinite: 50
  grad_clip: 2.0
  init: checkpoints/lafe_s21shift/last
  lr_schedule: cosine
  lr_final: 3.0e-06
  warmup: 50
runtime:
  device: cpu
  bf16: auto
  channels_last: true
  threads: 1
  progress: true
distill:
  teacher: checkpoints/hafe_disk_c224h3_s100
  bank: /work/data/bank_s17c320
