"""Synthetic ground truth: procedural material BTFs, a simulated flatbed scanner, a ColorChecker.

No measured BTF or real scan can be downloaded where this project is built, so it makes its own
ground truth, whose ABRDF is known everywhere: quality is then measured, not judged by eye.

Coordinates shared by every module here: a position on the sample is ``(u, v)`` in millimetres,
``u`` along increasing texel column, ``v`` along increasing texel row (down in the image), origin at
the top-left corner of the whole sample. Directions are in the BTF frame of docs/method.md 4:
x = increasing column, y = up in the image (decreasing row, i.e. towards -v), z = surface normal.
"""
