"""Evaluation (sec. III-D, V-B): detect -> match -> metrics -> pose -> report.

``astrofeat evaluate`` runs :func:`astrofeat.eval.run.evaluate`; every setting and metric is defined
in docs/evaluation.md. Modules: ``detect`` (sparse features from dense maps, pyramid), ``match``,
``metrics``, ``pose``, ``cache`` (hloc feature files), ``run``, ``plots``, ``report``, ``analytic``
(a sphere scene with exact geometry for checks and benchmarks).
"""
