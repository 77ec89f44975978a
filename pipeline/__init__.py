"""Run configuration, stages, caching/resume, manifests, the `udav` CLI and the demo."""
