"""Deprecated: LabelMe folder ingest moved to :mod:`ingest.labelme`."""

from scenes._moved import alias

__getattr__ = alias("scenes.labelme_ingest", "ingest.labelme")
