"""baselines package of udav-toolkit (see docs/ARCHITECTURE.md)."""
