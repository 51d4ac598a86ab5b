"""Hydra configs of the tool entry points (predict, export)."""
