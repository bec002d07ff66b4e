"""Conversion of user input to the float64 C-contiguous arrays the Rust core takes, and the checks
of scalar arguments (finite, in range, integer) whose errors name the argument."""

from __future__ import annotations

import math
import operator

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


def _num(x) -> str:
    """A bound as text: ``0``, ``0.5``, ``2**63 - 1``."""
    if isinstance(x, int) and x > 2**20 and (x + 1) & x == 0:
        return f"2**{x.bit_length()} - 1"
    return str(x) if isinstance(x, int) else f"{x:g}"


def _bounds(ge=None, gt=None, le=None, lt=None) -> str:
    """The condition ``ge``/``gt`` (lower) and ``le``/``lt`` (upper) as text: "> 0", "in [0, 1]"."""
    lo = (_num(ge), "[") if ge is not None else (_num(gt), "(") if gt is not None else None
    hi = (_num(le), "]") if le is not None else (_num(lt), ")") if lt is not None else None
    if lo and hi:
        return f"in {lo[1]}{lo[0]}, {hi[0]}{hi[1]}"
    if lo:
        return (">= " if lo[1] == "[" else "> ") + lo[0]
    if hi:
        return ("<= " if hi[1] == "]" else "< ") + hi[0]
    return ""


def _within(v: float, ge=None, gt=None, le=None, lt=None) -> bool:
    return not (
        (ge is not None and not v >= ge)
        or (gt is not None and not v > gt)
        or (le is not None and not v <= le)
        or (lt is not None and not v < lt)
    )


def finite(x, name: str, *, ge=None, gt=None, le=None, lt=None, allow_inf=False) -> float:
    """``x`` as a finite Python float within the bounds (``ge``: ≥, ``gt``: >, ``le``: ≤, ``lt``: <).

    TypeError naming ``name`` when ``x`` is not a real number, ValueError otherwise, e.g.
    ``"alpha: must be finite and >= 0, got nan"``. ``allow_inf``: ±∞ pass if within the bounds
    (NaN never does)."""
    v = as_scalar(x, name)
    number_ok = not math.isnan(v) if allow_inf else math.isfinite(v)
    if not (number_ok and _within(v, ge, gt, le, lt)):
        cond = _bounds(ge, gt, le, lt)
        what = "not NaN" if allow_inf else "finite"
        raise ValueError(f"{name}: must be {what}{' and ' + cond if cond else ''}, got {v!r}")
    return v


def integer(x, name: str, *, ge=None, le=None) -> int:
    """``x`` as a Python int within ``[ge, le]``: Python and NumPy integers are accepted, a float
    (even 3.0) is not — a count or an index is an integer. TypeError for booleans and non-numbers,
    ValueError for other numbers, both naming ``name``."""
    cond = _bounds(ge=ge, le=le)
    want = f"{name}: must be an integer{' ' + cond if cond else ''}"
    if isinstance(x, (bool, np.bool_)):
        raise TypeError(f"{want}, got {x!r}")
    if isinstance(x, (float, np.floating)):
        raise ValueError(f"{want}, got {float(x)!r}")
    try:
        v = operator.index(x)
    except TypeError:
        if isinstance(x, np.ndarray) and x.ndim == 0:
            return integer(x[()], name, ge=ge, le=le)
        raise TypeError(f"{want}, got {type(x).__name__}") from None
    if not _within(v, ge=ge, le=le):
        raise ValueError(f"{want}, got {v}")
    return int(v)


def choice(x, name: str, options) -> str:
    """``x`` if it is one of ``options`` (strings), else ValueError naming ``name``."""
    if not isinstance(x, str) or x not in options:
        raise ValueError(f"{name}: must be one of {tuple(options)}, got {x!r}")
    return x


def finite_array(x, name: str, ndim: int | None = None, *, ge=None, gt=None, le=None, lt=None):
    """``x`` as a float64 array (:func:`as_f64`) of finite values within the bounds; the first
    offending entry is named in the ValueError."""
    arr = as_f64(x, name, ndim)
    ok = np.isfinite(arr)
    if ge is not None:
        ok &= arr >= ge
    if gt is not None:
        ok &= arr > gt
    if le is not None:
        ok &= arr <= le
    if lt is not None:
        ok &= arr < lt
    if not ok.all():
        idx = tuple(int(i) for i in np.argwhere(~ok)[0])
        at = f" entry {idx[0] if len(idx) == 1 else idx}" if idx else ""
        cond = _bounds(ge, gt, le, lt)
        raise ValueError(
            f"{name}:{at} must be finite{' and ' + cond if cond else ''}, got {float(arr[idx])!r}"
        )
    return arr


def symmetric_matrix(x, name: str, n: int, *, definite: bool) -> np.ndarray:
    """``x`` as a finite symmetric (n, n) float64 matrix that is positive definite (``definite``) or
    positive semidefinite (eigenvalues ≥ −1e-12·max|eig|); ValueError naming ``name`` otherwise."""
    a = finite_array(x, name, 2)
    if a.shape != (n, n):
        raise ValueError(f"{name}: expected shape ({n}, {n}), got {a.shape}")
    scale = float(np.abs(a).max()) if a.size else 0.0
    if not np.allclose(a, a.T, rtol=0.0, atol=1e-12 * max(scale, 1e-300)):
        raise ValueError(f"{name}: must be symmetric")
    kind = "positive definite" if definite else "positive semidefinite"
    w = np.linalg.eigvalsh(a) if n else np.zeros(0)
    if n and (w.min() <= 0 if definite else w.min() < -1e-12 * max(float(np.abs(w).max()), 1e-300)):
        raise ValueError(f"{name}: must be symmetric {kind} (smallest eigenvalue {w.min():.3g})")
    return a
