"""Getting flights in: drone video and DJI SRT telemetry, LabelMe folders both ways, frame
subsampling, and the up-front validation of a flight folder's inputs.

Everything here turns files from outside the toolkit into the flight layout of
:mod:`scenes.flight` (or back out, for annotation); the run and the CLI call it.
"""
