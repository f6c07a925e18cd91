# Hyperparameter search for HAFE-R2D2 (R2D2-U): the search space of Table 5 (sec. V-A-2).
# Run:    astrofeat tune configs/search_hafe_r2d2.yaml --out runs/search_hafe_r2d2
# Report: astrofeat tune report runs/search_hafe_r2d2
# Each trial trains hafe_r2d2.yaml (this folder) with the point's overrides and validates M-Score every
# r0 steps; its score is the best M-Score over its validations. See docs/tuning.md.
name: search-hafe-r2d2
trials: 243
max_failures: 2
asha: {eta: 3, r0: 1500, r_max: 24000}        # decisions at 1500, 4500, 13500 steps
searcher: {n_initial: 10, gp_startup_trials: 10, seed: 0}
resources: {cpus_per_trial: 2, gpus_per_trial: 0}   # on GPU nodes: --gpus-per-trial 1
trial:
  runner: astrofeat_train
  train_config: hafe_r2d2.yaml
  objective_metric: m_score
  objective_mode: max
space:
  # loss (eq. 2-6)
  - {name: alpha, label: '$\alpha$', group: loss, key: loss.config.alpha, type: uni, initial: [0.23, 0.27], range: [0.1, 1.0]}
  - {name: beta, label: '$\beta$', group: loss, key: loss.config.beta, type: uni, initial: [0.18, 0.22], range: [0.05, 0.5]}
  - {name: kappa, label: '$\kappa$', group: loss, key: loss.config.kappa, type: uni, initial: [0.58, 0.62], range: [0.5, 0.99]}
  - {name: n_rep, label: '$n_{rep}$', group: loss, key: loss.config.n_rep, type: int, initial: [23, 25], range: [16, 32]}
  - {name: r_pos, label: '$r_{pos}$', group: loss, key: loss.config.r_pos, type: int, initial: [1, 2], range: [1, 5]}
  - {name: r_neg, label: '$r_{neg}$', group: loss, key: loss.config.r_neg, type: int, initial: [9, 11], range: [6, 20]}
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
