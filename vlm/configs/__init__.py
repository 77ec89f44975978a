"""Example `udav plan vlm` configurations (package data)."""
