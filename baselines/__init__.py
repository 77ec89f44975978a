"""baselines package of udav-toolkit (see DESIGN.md)."""
