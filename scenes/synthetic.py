"""Deprecated: the sample-world simulator moved to :mod:`synthetic`."""

from scenes._moved import alias

__getattr__ = alias("scenes.synthetic", "synthetic")
