"""Fitted texture sets: a Principled BSDF per texel (``btf fit``), calibrated against Cycles.

:mod:`.principled` is the forward model, :mod:`.fit` the per-texel fit, :mod:`.textureset` the
files (Node Wrangler names, the ``<name>_textureset.json`` contract), :mod:`.cli` the command.
"""
