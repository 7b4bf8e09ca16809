"""Input validation: every bad input names the parameter and the allowed range."""

from __future__ import annotations

import math
import os
from typing import Any

import jax
import numpy as np


class ParameterError(ValueError):
    """A parameter is outside its allowed range.  The message names both."""


class SimulationError(RuntimeError):
    """A run went wrong (NaN/Inf, overflow that could not be fixed, instability).

    The message says which quantity blew up, at which step, and the likely cause.
    """


def is_real_number(value: Any, *, scalar: bool = True) -> bool:
    """Whether ``value`` is a real number: a Python or numpy int or float, a 0-d array of one, or (``scalar=False``)
    an array of them.  Booleans, strings, complex numbers and objects are not (``"1.0"`` and ``True`` pass numpy's
    conversion in the range checks and were read as 1.0).  A jax tracer counts as one: it cannot be inspected."""
    if isinstance(value, jax.core.Tracer):
        return True
    if isinstance(value, (bool, np.bool_, str, bytes)):
        return False
    try:
        arr = np.asarray(value)
    except Exception:
        return False
    return arr.dtype.kind in "iuf" and (not scalar or arr.ndim == 0)


def real_array(name: str, value: Any, interval: str = "") -> np.ndarray | None:
    """Concrete float view of ``value``, or None when it holds a tracer (inside jit/grad: not checkable).

    Only real numbers (and arrays of them) pass; anything else is a ParameterError naming ``name``: a
    string ("abc" raised a raw float() error later), a boolean (True was read as 1.0), a complex number
    (cut to its real part), a ragged list.  ``None`` becomes NaN (refused by the finite checks)."""
    if isinstance(value, jax.core.Tracer):
        return None
    if value is None:
        return np.asarray(np.nan)
    try:
        arr = np.asarray(value)
    except (jax.errors.TracerArrayConversionError, jax.errors.ConcretizationTypeError):
        return None  # a sequence holding tracers
    except Exception:
        arr = None
    if arr is None or arr.dtype.kind not in "iuf":
        where = f" in {interval}" if interval else ""
        raise ParameterError(f"{name} must be a real number (or an array of them){where}; got {value!r}")
    return arr.astype(float)


def check_range(
    name: str,
    value: Any,
    low: float | None = None,
    high: float | None = None,
    *,
    low_inclusive: bool = True,
    high_inclusive: bool = True,
) -> None:
    """Raise :class:`ParameterError` unless every element of ``value`` lies in the range.

    Traced values (inside ``jit``/``grad``/``vmap``) cannot be inspected and are
    passed through: validation happens where concrete values enter.
    """
    lo = "-inf" if low is None else f"{low:g}"
    hi = "inf" if high is None else f"{high:g}"
    interval = f"{'[' if low_inclusive and low is not None else '('}{lo}, {hi}{']' if high_inclusive and high is not None else ')'}"
    arr = real_array(name, value, interval)
    if arr is None:
        return
    if not np.all(np.isfinite(arr)):
        raise ParameterError(f"{name} must be finite and in {interval}; got {_show(arr)}")
    bad = np.zeros(arr.shape, dtype=bool)
    if low is not None:
        bad |= (arr < low) if low_inclusive else (arr <= low)
    if high is not None:
        bad |= (arr > high) if high_inclusive else (arr >= high)
    if np.any(bad):
        raise ParameterError(f"{name} must be in {interval}; got {_show(arr[bad] if arr.ndim else arr)}")


def check_integer(name: str, value: Any, low: int) -> None:
    """Raise :class:`ParameterError` unless ``value`` is an integer (not a bool or a float) ``>= low``."""
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < low:
        raise ParameterError(f"{name} must be an integer >= {low}; got {value!r}")


def check_positive(name: str, value: Any) -> None:
    """``value > 0`` elementwise."""
    check_range(name, value, 0.0, None, low_inclusive=False)


def is_plain_file_name(name: Any) -> bool:
    """A non-empty file name without a directory part (no ``/``, ``\\`` or NUL, not ``.`` or ``..``): what a writer
    may put into its output directory (a directory part failed late, or wrote outside it)."""
    return isinstance(name, str) and bool(name.strip()) and not any(c in name for c in "/\\\0") and name not in (".", "..")


def _show(arr: np.ndarray) -> str:
    flat = np.ravel(arr)
    if flat.size == 1:
        return f"{flat[0]:g}" if math.isfinite(flat[0]) else str(flat[0])
    head = ", ".join(f"{v:g}" for v in flat[:4])
    return f"[{head}{', ...' if flat.size > 4 else ''}] ({flat.size} values)"


def check_output_file(name: str, path) -> None:
    """Raise :class:`ParameterError` unless ``path`` can be written as a file (before anything is computed)."""
    path = os.path.abspath(os.fspath(path))
    parent = os.path.dirname(path)
    if os.path.isdir(path):
        raise ParameterError(f"{name} {path!r} is a directory; expected a file path")
    if not os.path.isdir(parent):
        raise ParameterError(f"{name} {path!r}: directory {parent!r} does not exist")
    if not os.access(parent, os.W_OK):
        raise ParameterError(f"{name} {path!r}: directory {parent!r} is not writable")


def check_out_dir(out_dir: str | os.PathLike, name: str = "out_dir") -> None:
    """Raise :class:`ParameterError` unless ``out_dir`` is, or can be created as, a writable directory."""
    path = os.path.abspath(os.fspath(out_dir))
    if os.path.exists(path) and not os.path.isdir(path):
        raise ParameterError(f"{name} {path!r} is an existing file, not a directory")
    parent = path
    while not os.path.exists(parent):  # the nearest existing ancestor must be a writable directory
        parent = os.path.dirname(parent)
    if not os.path.isdir(parent):
        raise ParameterError(f"{name} {path!r} cannot be created: {parent!r} is a file, not a directory")
    if not os.access(parent, os.W_OK):
        raise ParameterError(f"{name} {path!r}: {parent!r} is not writable")
