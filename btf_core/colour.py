"""Colour models and dynamic-range reduction of the Bonn BTF formats.

A Bonn file factorises its data in a decorrelated (and often logarithmic) space. Decoding,
as btflib does it: factor product -> undo the colour model -> undo the dynamic-range
reduction -> divide by cos(theta_light) when the file's cosine flag is set.

Colour model ids are those of the Bonn readers (btflib ``undecorrelate.m``). Only models whose
inverse is fully specified by public readers are implemented; the others raise
:class:`BTFUnsupportedError` naming the model, so a file that uses them can still be read,
inspected and rewritten, just not decoded.
"""

from __future__ import annotations

import numpy as np

from .errors import BTFUnsupportedError, BTFValueError

#: The epsilon every public Bonn reader hard-codes for log encodings.
EPS = 1e-5

RGB, YUV, LAB, PCA, YCOCG = 0, 1, 2, 3, 4
YLOG_UV, YLOG_ULOG_VLOG, YLOG_UDIVY_VDIVY, LOG_RGB = 9, 10, 11, 12

COLOUR_MODEL_NAMES = {
    0: "RGB", 1: "YUV", 2: "Lab", 3: "PCA", 4: "YCoCg", 5: "spectral", 6: "spectral (log)",
    9: "Ylog_UV", 10: "Ylog_Ulog_Vlog", 11: "Ylog_UdivY_VdivY", 12: "logRGB",
}
SUPPORTED_MODELS = (RGB, YUV, PCA, YCOCG, YLOG_UV, YLOG_UDIVY_VDIVY, LOG_RGB)

# BT.601 analog YUV, as in btflib and SparseBTF.
RGB_TO_YUV = np.array([[0.299, 0.587, 0.114],
                       [-0.14713, -0.28886, 0.436],
                       [0.615, -0.51499, -0.10001]])
# btflib's inverse matrix (rows give R, G, B from Y, U, V); kept as published rather than
# inv(RGB_TO_YUV) so that decoded values match the reference readers to the last digit.
YUV_TO_RGB = np.array([[1.0, 0.0, 1.13983],
                       [1.0, -0.39465, -0.58060],
                       [1.0, 2.03211, 0.0]])


def model_name(model: int) -> str:
    return COLOUR_MODEL_NAMES.get(int(model), f"unknown ({model})")


def _check_channels(values: np.ndarray, model: int) -> None:
    if values.shape[-1] != 3:
        raise BTFValueError(
            f"colour model {model} ({model_name(model)}) needs 3 channels; got {values.shape[-1]}")


def to_rgb(values, model: int, *, mean=None, matrix=None) -> np.ndarray:
    """Undo colour model ``model`` on ``values`` (..., channels), returning linear RGB (..., 3).

    ``mean`` (3,) and ``matrix`` (3, 3) are the file header's colour mean and transformation
    matrix, used by the PCA model only (rgb = values @ matrix + mean).
    """
    v = np.asarray(values, dtype=np.float64)
    model = int(model)
    if model == RGB:
        return v
    if model == LOG_RGB:
        return np.exp(v) - EPS
    _check_channels(v, model)
    if model == YUV:
        return v @ YUV_TO_RGB.T
    if model == YLOG_UV:
        y = np.exp(v[..., 0]) - EPS
        return np.stack([y, v[..., 1], v[..., 2]], axis=-1) @ YUV_TO_RGB.T
    if model == YLOG_UDIVY_VDIVY:
        y = np.exp(v[..., 0]) - EPS
        s = y + EPS
        return np.stack([y, v[..., 1] * s, v[..., 2] * s], axis=-1) @ YUV_TO_RGB.T
    if model == PCA:
        if mean is None or matrix is None:
            raise BTFValueError("colour model 3 (PCA) needs the header's colour mean and matrix")
        return v @ np.asarray(matrix, dtype=np.float64) + np.asarray(mean, dtype=np.float64)
    if model == YCOCG:
        y, co, cg = v[..., 0], v[..., 1], v[..., 2]
        return np.stack([y + co - cg, y + cg, y - co - cg], axis=-1)
    raise BTFUnsupportedError(
        f"colour model {model} ({model_name(model)}) cannot be decoded; supported: "
        + ", ".join(f"{m} ({model_name(m)})" for m in SUPPORTED_MODELS))


def _float(a) -> np.ndarray:
    """``a`` as a float array, keeping float32 input in float32 (block sources of the SVD are large)."""
    a = np.asarray(a)
    return a if a.dtype in (np.float32, np.float64) else a.astype(np.float64)


_RGB_TO_YUV_EXACT = np.linalg.inv(YUV_TO_RGB)
_RGB_TO_YCOCG = np.array([[0.25, 0.5, 0.25], [0.5, 0.0, -0.5], [-0.25, 0.5, -0.25]])


# Values per channel converted at a time: small enough that the temporaries stay in cache.
_PLANAR_CHUNK = 1 << 16


def from_rgb_planar(rgb, model: int) -> np.ndarray:
    """:func:`from_rgb` returning channel planes (3, ...): each channel contiguous, which is what
    a per-channel factorisation consumes; computed in place, in the input's float dtype."""
    c = _float(rgb)
    nc = c.shape[-1]
    out = np.empty((nc,) + c.shape[:-1], c.dtype)
    flat_in = c.reshape(-1, nc)
    flat_out = out.reshape(nc, -1)
    for s in range(0, flat_in.shape[0], _PLANAR_CHUNK):
        _planar_into(flat_in[s:s + _PLANAR_CHUNK], int(model), flat_out[:, s:s + _PLANAR_CHUNK])
    return out


def _planar_into(c: np.ndarray, model: int, out: np.ndarray) -> None:
    eps = c.dtype.type(EPS)
    nc = c.shape[-1]
    if model in (RGB, LOG_RGB):
        for i in range(nc):
            out[i] = c[..., i]
            if model == LOG_RGB:
                np.maximum(out[i], 0, out=out[i])
                out[i] += eps
                np.log(out[i], out=out[i])
        return
    _check_channels(c, model)
    if model not in (YUV, YLOG_UV, YLOG_UDIVY_VDIVY, YCOCG):
        raise BTFUnsupportedError(f"colour model {model} ({model_name(model)}) cannot be used for encoding; "
                                  "use 0 (RGB), 1 (YUV), 4 (YCoCg), 9, 11 or 12")
    # Solve with the decoder's own matrix so that from_rgb followed by to_rgb is exact.
    m = (_RGB_TO_YCOCG if model == YCOCG else _RGB_TO_YUV_EXACT).astype(c.dtype)
    for i in range(3):
        np.multiply(c[..., 0], m[i, 0], out=out[i])
        out[i] += m[i, 1] * c[..., 1]
        out[i] += m[i, 2] * c[..., 2]
    if model in (YLOG_UV, YLOG_UDIVY_VDIVY):
        y = out[0]
        np.maximum(y, 0, out=y)
        y += eps
        if model == YLOG_UDIVY_VDIVY:
            out[1] /= y
            out[2] /= y
        np.log(y, out=y)


def from_rgb(rgb, model: int) -> np.ndarray:
    """Apply colour model ``model`` to linear RGB (..., 3): the inverse of :func:`to_rgb`.

    Used when building a compressed BTF; float32 input stays float32. Log models clamp negative
    input to 0 first, since measured reflectance is non-negative and log of a negative value is
    undefined. (The result is a channels-last view of :func:`from_rgb_planar`.)

    >>> x = np.array([[0.2, 0.5, 0.1]])
    >>> bool(np.allclose(to_rgb(from_rgb(x, 11), 11), x, atol=1e-4))
    True
    """
    return np.moveaxis(from_rgb_planar(rgb, model), 0, -1)


def restore_dynamic_range(values, method: int) -> np.ndarray:
    """Undo the FMF dynamic-range reduction: method 0 is none, any other is log(x + eps)."""
    v = np.asarray(values, dtype=np.float64)
    if int(method) == 0:
        return v
    return np.exp(v) - EPS


def reduce_dynamic_range(values, method: int) -> np.ndarray:
    v = _float(values)
    if int(method) == 0:
        return v
    return np.log(np.maximum(v, 0) + v.dtype.type(EPS))


def linear_to_srgb(x) -> np.ndarray:
    """sRGB-encode linear values (clipped to [0, 1]) for 8/16-bit previews; float32."""
    x = np.clip(np.asarray(x, dtype=np.float64), 0.0, 1.0)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1 / 2.4) - 0.055).astype(np.float32)
