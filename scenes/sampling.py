"""Deprecated: the sampler contract moved to :mod:`planning.protocol`."""

from scenes._moved import alias

__getattr__ = alias("scenes.sampling", "planning.protocol")
