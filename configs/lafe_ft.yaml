# LAFE (MobileNetV3-Large backbone) distilled from a DISK-family teacher (issue 14): the teacher is the
# pretrained peer disk-orig or a HAFE-DISK fine-tuned from it (set distill.teacher to its run folder,
# e.g. runs/hafe_disk_ft/best), the student starts from the shipped lafe. CPU-sized batch and crop
# (the paper: 32 x 448^2); development bodies only. Render the data first (checkpoints/README.md):
#   astrofeat train configs/lafe_ft.yaml --out runs/lafe_ft
name: lafe-ft
model:
  name: lafe
  config:
    backbone: mn3
    desc_se: false
loss:
  name: distill
distill:
  teacher: disk-orig
data:
  datasets:
  - /work/data/train_proc16
  - /work/data/train_bennu
  - /work/data/train_itokawa
  - /work/data/train_kw4alpha
  - /work/data/train_psyche
  crop: 192
  val_crop: 512
  val_max: 16
  homography_pairs: true
  workers: 1
  augment:
    min_edge: 256
    max_edge: 1024
    noise: 0.0
    gain: 1.2
    rotation_deg: 17.4
    projection: 0.701
    student_gain: 1.29
    student_noise: 0.0067
train:
  init: lafe
  steps: 6000
  batch: 8
  lr: 3.0e-4
  weight_decay: 1.78e-9
  grad_clip: 2.0
  seed: 0
  val_every: 100
  checkpoint_every: 25
  log_every: 10
runtime:
  device: cpu
  bf16: auto
  channels_last: true
  threads: 1
