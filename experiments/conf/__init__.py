"""Hydra configs of the entry points (a package so Hydra finds them installed)."""
