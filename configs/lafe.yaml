# LAFE (sec. III-B): MobileNetV3-Large backbone, no descriptor-head SE, distilled from HAFE-R2D2 with
# eq. 13; Table 6 result values. The six-step single-image pipeline (sec. III-C) uses the
# teacher's augmentation values (Table 5). Paper training (sec. V-A): Adam lr 1e-3, batch 32 x 448^2.
# On a CPU that batch is slow (the teacher runs on every image): e.g. train.batch=8 data.crop=224.
# The teacher is the shipped hafe-r2d2 by name, or a checkpoint directory:
#   astrofeat train configs/lafe.yaml distill.teacher=runs/hafe_r2d2/best --out runs/lafe
name: lafe
model:
  name: lafe
  config:
    backbone: mn3
    desc_se: false
loss:
  name: distill
distill:
  teacher: hafe-r2d2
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
  crop: 448
  val_max: 64
  workers: 2
  augment:
    min_edge: 256
    max_edge: 1024
    noise: 0.0           # lambda_n
    gain: 1.2            # lambda_g (not optimised in the paper)
    rotation_deg: 17.4   # lambda_r (eq. 14)
    projection: 0.701    # lambda_p (eq. 14)
    student_gain: 1.29    # lambda_g^st (Table 6)
    student_noise: 0.0067  # lambda_sigma^st (Table 6)
train:
  steps: 24000
  batch: 32
  lr: 1.0e-3
  weight_decay: 1.78e-9
  seed: 0
  val_every: 1500
  checkpoint_every: 250
runtime:
  device: cpu
  bf16: auto
  channels_last: true
