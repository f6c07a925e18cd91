# Hyperparameter search for LAFE (distilled from HAFE-R2D2): the search space of Table 6 (sec. V-A-3).
# Run:    astrofeat tune configs/search_lafe.yaml --out runs/search_lafe
# Report: astrofeat tune report runs/search_lafe
# Each trial trains lafe.yaml (this folder) with the point's overrides; the score is the negated
# validation loss (eq. 13), the best over its validations. No synthetic data (sec. III-E-3).
name: search-lafe
trials: 243
max_failures: 2
asha: {eta: 3, r0: 1500, r_max: 24000}        # decisions at 1500, 4500, 13500 steps
searcher: {n_initial: 10, gp_startup_trials: 10, seed: 0}
resources: {cpus_per_trial: 2, gpus_per_trial: 0}   # on GPU nodes: --gpus-per-trial 1
trial:
  runner: astrofeat_train
  train_config: lafe.yaml
  objective_metric: val_loss
  objective_mode: min                         # score = -val_loss, the negated validation loss
space:
  # model (sec. III-B-1)
  - {name: arch, label: arch, group: model, key: model.config.backbone, type: cat, initial: [mn2], range: [mn2, mn3, en0]}
  - {name: desc_se, label: desc-se, group: model, key: model.config.desc_se, type: cat, initial: [true], range: [true, false]}
  # optimiser (Adam)
  - {name: wd, label: wd, group: opt, key: train.weight_decay, type: log, initial: [0.9e-8, 1.1e-8], range: [1.0e-9, 1.0e-5]}
  # student-only augmentation (end of sec. III-C)
  - {name: lambda_g_st, label: '$\lambda_g^{st}$', group: data, key: data.augment.student_gain, type: uni, initial: [1.08, 1.12], range: [1.0, 1.3]}
  - {name: lambda_sigma_st, label: '$\lambda_\sigma^{st}$', group: data, key: data.augment.student_noise, type: uni, initial: [0.01, 0.02], range: [0.0, 0.1]}
