"""Deprecated: video ingest moved to :mod:`ingest.video`."""

from scenes._moved import alias

__getattr__ = alias("scenes.video", "ingest.video")
