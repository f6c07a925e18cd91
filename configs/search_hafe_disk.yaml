# Hyperparameter search for HAFE-DISK: the search space of Table 4 (sec. V-A-1).
# Run:    astrofeat tune configs/search_hafe_disk.yaml --out runs/search_hafe_disk
# Report: astrofeat tune report runs/search_hafe_disk
# Each trial trains hafe_disk.yaml (this folder) with the point's overrides and validates M-Score every
# r0 steps; its score is the best M-Score over its validations. See docs/tuning.md.
name: search-hafe-disk
trials: 243
max_failures: 2
asha: {eta: 3, r0: 1500, r_max: 24000}        # decisions at 1500, 4500, 13500 steps
searcher: {n_initial: 10, gp_startup_trials: 10, seed: 0}
resources: {cpus_per_trial: 2, gpus_per_trial: 0}   # on GPU nodes: --gpus-per-trial 1
trial:
  runner: astrofeat_train
  train_config: hafe_disk.yaml
  objective_metric: m_score
  objective_mode: max
space:
  # loss (eq. 7-12)
  - {name: rho_fp, label: '$\rho_{fp}$', group: loss, key: loss.config.rho_fp, type: uni, initial: [0.23, 0.27], range: [0.0, 0.5]}
  - {name: h, label: '$h$', group: loss, key: loss.config.h, type: cat, initial: [8], range: [6, 8, 12]}
  - {name: theta_M, label: '$\theta_M$', group: loss, key: loss.config.theta_M, type: log, initial: [48, 52], range: [20, 500]}
  - {name: epsilon, label: '$\epsilon$', group: loss, key: loss.config.epsilon, type: uni, initial: [1.4, 1.6], range: [1.0, 5.0]}
  # optimiser (Adam)
  - {name: wd, label: wd, group: opt, key: train.weight_decay, type: log, initial: [0.9e-6, 1.1e-6], range: [1.0e-8, 1.0e-3]}
  # data augmentation (sec. III-C, eq. 14)
  - {name: lambda_r, label: '$\lambda_r$', group: data, key: data.augment.rotation_deg, type: uni, initial: [8, 12], range: [0, 20]}
  - {name: lambda_p, label: '$\lambda_p$', group: data, key: data.augment.projection, type: uni, initial: [0.45, 0.55], range: [0.2, 0.9]}
  - {name: lambda_n, label: '$\lambda_n$', group: data, key: data.augment.noise, type: uni, initial: [0.08, 0.12], range: [0.0, 0.3]}
  # synth: also train on the synthetic pair set (sec. IV-C). `false` keeps the train config's datasets;
  # `true` trains on the list below: set it to your datasets (paths relative to where you run astrofeat),
  # or search without it: `astrofeat tune ... 'fixed={synth: false}'`.
  - name: synth
    label: synth
    group: data
    type: cat
    initial: [false]
    range: [false, true]
    choice_overrides:
      "false": []
      "true": ["data.datasets=[datasets/train,datasets/synthetic]"]
