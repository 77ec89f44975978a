"""eval package of udav-toolkit: scoring planned paths and the paper's tables and figures.

Modules (import what you need; ``figures`` pulls in matplotlib):

- :mod:`eval.metrics` -- ADE, Mid-ADE, Chamfer, Hausdorff, FDE, length ratio
  (:func:`eval.metrics.score_pair`, vectorised :func:`eval.metrics.score_batch`).
- :mod:`eval.scoring` -- predictions x references -> ``per_query`` rows, validity policy.
- :mod:`eval.stats` -- summaries, Spearman, paired Wilcoxon + bootstrap, Holm, quintiles,
  threshold sweep.
- :mod:`eval.tables` -- :class:`eval.tables.ScoreTable` and the paper's tables.
- :mod:`eval.figures` -- the paper's figures (PNG, headless).
- :mod:`eval.traversability` -- collision, clearance, cost, curvature, feasibility,
  route-set similarity from class masks.
- :mod:`eval.outputs` -- the score folder written by ``udav score``.
"""
