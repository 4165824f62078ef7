"""Scan preparation: register the four flatbed scans automatically, correct their colour, and
resample them to the BTF's texel pitch (``btf prepare``)."""
