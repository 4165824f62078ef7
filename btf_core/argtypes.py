"""Argument types of the ``btf`` commands and of the declared parameters (:mod:`btf_core.params`):
each parses one option's text and says what it expected. Imports nothing of the tool."""

from __future__ import annotations

import argparse


def angles(text: str) -> tuple[float, float]:
    try:
        theta, phi = (float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: expected THETA,PHI in degrees, e.g. 22,180") from None
    if not (0.0 <= theta <= 90.0):
        raise argparse.ArgumentTypeError(f"theta {theta}: expected 0 to 90 degrees")
    return theta, phi


def size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: expected WIDTHxHEIGHT, e.g. 128x128") from None
    if w < 1 or h < 1:
        raise argparse.ArgumentTypeError(f"{text!r}: expected positive sizes")
    return w, h


def ks(text: str) -> tuple[int, ...]:
    try:
        ks = [int(v) for v in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: expected K or K_R,K_G,K_B") from None
    if len(ks) not in (1, 3) or min(ks) < 1:
        raise argparse.ArgumentTypeError(f"{text!r}: expected one or three positive integers")
    return tuple(ks)


def origin(text):
    try:
        x, y = (int(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: expected X,Y in texels") from None
    return x, y
