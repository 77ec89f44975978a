"""Deprecated: the predictions log moved to :mod:`planning.log`."""

from scenes._moved import alias

__getattr__ = alias("scenes.predlog", "planning.log")
