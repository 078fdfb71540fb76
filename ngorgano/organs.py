"""Organ-shaped geometry builders: ``lung_bud`` and ``limb_bud``."""
