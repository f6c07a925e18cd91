# configs/lafe_ft_nce.yaml trained from a teacher bank (train/teacher_bank.py): the teacher's cell targets
# on 4000 crops of the training stream, computed once, so a step costs the student's forward and backward
# only (the crops repeat every 4000 samples; the student's gain and noise are drawn anew):
#   astrofeat distill-bank configs/lafe_ft_nce.yaml --size 4000 --out /work/data/bank_lafe_ft_nce
#   astrofeat train configs/lafe_ft_nce_bank.yaml --out runs/lafe_ft_nce_bank
name: lafe-ft-nce-bank
model:
  name: lafe
  config:
    backbone: mn3
    desc_se: false
loss:
  name: distill
  config:
    detection_target: cell
    descriptor_target: peak
    descriptor_sampling: bilinear
    descriptor_cells: held
    descriptor_loss: infonce
    temperature: 0.1
distill:
  teacher: checkpoints/hafe_disk_ft_s200
  bank: /work/data/bank_lafe_ft_nce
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
  lr: 1.0e-3
  weight_decay: 1.78e-9
  grad_clip: 2.0
  seed: 0
  val_every: 250
  checkpoint_every: 100
  log_every: 10
runtime:
  device: cpu
  bf16: auto
  channels_last: true
  threads: 1
