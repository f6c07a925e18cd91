"""Hyperparameter search (sec. III-E, V-A, Tables 4-6): Ray Tune with ASHA and GP Bayesian optimisation.

``spaces`` (search spaces as data), ``config`` (the typed search config), ``trial`` (the trial
function and the :class:`~astrofeat.tune.trial.TrialRunner` interface), ``trainable`` (trials that
run ``astrofeat train``), ``synthetic`` (a cheap known objective), ``search`` (the driver),
``results`` (trial tables), ``report`` (GP surrogate, table, partial-dependence plots). See
docs/tuning.md. Ray is imported only by the driver and the trials.
"""
