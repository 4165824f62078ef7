"""The error measures that the evaluation, the automatic parameters and the fit share.

ABRDF values are compared in log space, ``log(max(v, 0) + eps)``, so that dark (light, view) pairs
count as much as bright ones; ``eps`` (1/sr, the ABRDF's units) keeps a black value finite.

Example
-------
>>> import numpy as np
>>> round(log_rmse(np.array([0.5, 1.0]), np.array([0.5, 1.0])), 6)
0.0
>>> bool(log_rmse(np.array([0.1]), np.array([0.2])) > 0.6)
True
"""

from __future__ import annotations

import numpy as np

#: the log offset of every log error in the tool (1/sr)
LOG_EPS = 0.01


def log_abrdf(values, eps: float = LOG_EPS) -> np.ndarray:
    """``log(max(values, 0) + eps)``, float64, any shape."""
    return np.log(np.maximum(np.asarray(values, np.float64), 0.0) + eps)


def log_error(values, truth, eps: float = LOG_EPS) -> np.ndarray:
    """Per-value log error of ``values`` against ``truth`` (same shapes)."""
    return log_abrdf(values, eps) - log_abrdf(truth, eps)


def log_rmse(values, truth, eps: float = LOG_EPS) -> float:
    """Root mean square of :func:`log_error` over all values."""
    return float(np.sqrt(np.mean(log_error(values, truth, eps) ** 2)))
