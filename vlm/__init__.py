"""The VLM planner and UDAV (paper, Method): prompts, backends, parser, consensus, controller.

Modules (import what you need; nothing heavy is imported here):

- :mod:`vlm.geometry` -- smart_resize, model views, answer conventions, crops I2 / I3.
- :mod:`vlm.prompts` -- Prompt 1 / Prompt 2 (templates in ``vlm/prompt_templates/``), messages, schema.
- :mod:`vlm.parser` -- answer text -> 16 waypoints or a reason.
- :mod:`vlm.consensus` -- D_T, medoid, covariance, u_i, uncertain regions (Eqs. 2-4).
- :mod:`vlm.udav` -- the controller over any TrajectorySampler (Eq. selective_replanning),
  threshold sweeps in one pass; :mod:`vlm.runner` -- prediction records, resumable planning.
- :mod:`vlm.sampler` -- the VLM as a TrajectorySampler; :mod:`vlm.cache` -- response cache.
- :mod:`vlm.backends` -- transformers (local) and OpenAI-compatible HTTP (vLLM).
- :mod:`vlm.tune` -- choose tau on validation queries; :mod:`vlm.plan` -- `udav plan vlm`.
"""
