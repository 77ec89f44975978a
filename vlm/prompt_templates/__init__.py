"""Versioned prompt template files (package data): <kind>_<version>.txt."""
