"""The planner contract: what every planner implements and the one writer of its records.

* :mod:`planning.protocol`: :class:`~planning.protocol.Planner` (one record per query, with a
  ``fingerprint``) and :class:`~planning.protocol.TrajectorySampler` (K stochastic samples and
  a reconsideration, what UDAV needs), with the sample containers they return;
* :mod:`planning.log`: :class:`~planning.log.PredictionLog`, the locked, resumable predictions
  JSONL, and :func:`~planning.log.plan_into_log`, the one loop that reconciles a log with a
  planner's current fingerprints and plans what is missing or stale.

Planners live in ``baselines/`` (grid A*, stochastic A*) and ``vlm/`` (Qwen2.5-VL and the
other families); the run registers them in :mod:`pipeline.planners`.
"""
