"""Conversion of user input to the float64 C-contiguous arrays the Rust core takes."""

from __future__ import annotations

import numpy as np


def as_f64(x, name: str, ndim: int | None = None) -> np.ndarray:
    """Return ``x`` as a C-contiguous float64 array, raising ValueError/TypeError that name ``name``."""
    if isinstance(x, np.ndarray) and x.dtype == np.float64 and x.flags.c_contiguous:
        arr = x
    else:
        if isinstance(x, np.ndarray) and x.dtype.kind not in "biuf":
            raise TypeError(f"{name}: expected a real numeric array, got dtype {x.dtype}")
        try:
            arr = np.ascontiguousarray(x, dtype=np.float64)
        except (TypeError, ValueError) as e:
            raise TypeError(f"{name}: cannot convert to a float64 array ({e})") from None
    if ndim is not None and arr.ndim != ndim:
        raise ValueError(f"{name}: expected a {ndim}-D array, got shape {arr.shape}")
    return arr


def as_scalar(x, name: str) -> float:
    """Return ``x`` as a Python float, raising TypeError naming ``name``."""
    if isinstance(x, (bool, np.bool_)) or isinstance(x, (str, bytes)):
        raise TypeError(f"{name}: expected a real number, got {type(x).__name__}")
    if isinstance(x, np.ndarray) and x.ndim != 0:
        raise TypeError(f"{name}: expected a real number, got an array of shape {x.shape}")
    try:
        v = float(x)
    except (TypeError, ValueError):
        raise TypeError(f"{name}: expected a real number, got {type(x).__name__}") from None
    return v
