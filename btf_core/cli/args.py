"""Argument types of the ``btf`` commands (:mod:`btf_core.argtypes`, shared with the declared
parameters)."""

from ..argtypes import angles, ks, origin, size

__all__ = ["angles", "ks", "origin", "size"]
