"""Precision control: float32 by default, float64 on request, always scoped.

``with precision("float64"): ...`` enables 64-bit JAX inside the block only
(``jax.enable_x64`` as a context manager); nothing global is flipped at import.
Arrays must be *created* inside the block to be float64.
"""

from __future__ import annotations

import contextlib
import dataclasses
from collections.abc import Iterator

import jax
import jax.numpy as jnp

from particlejax.core.validation import ParameterError

_ALLOWED = ("float32", "float64")


@contextlib.contextmanager
def precision(dtype: str = "float32") -> Iterator[None]:
    """Scope in which new JAX arrays default to ``dtype`` ("float32" or "float64")."""
    if dtype not in _ALLOWED:
        raise ParameterError(f"precision must be one of {_ALLOWED}; got {dtype!r}")
    with jax.enable_x64(dtype == "float64"):
        yield


def default_float() -> jnp.dtype:
    """The float dtype new arrays get in the current scope."""
    return jnp.zeros(()).dtype


def require_scope(dtype, what: str, remedy: str) -> None:
    """Refuse float64 data used outside a ``precision("float64")`` scope.

    Outside the scope JAX silently truncates every float64 constant and new array to float32, so float64
    data would be processed partly in float32 -- results that look like float64 but are not.  Dtypes are
    static, so calling this at trace time costs nothing in the compiled program.  ``what`` names the data
    ("a float64 SPH state"), ``remedy`` says what to do instead.
    """
    if jnp.dtype(dtype) == jnp.float64 and jax.dtypes.canonicalize_dtype(jnp.float64) != jnp.float64:
        raise ParameterError(f"precision must be 'float64' while {what} is used: {remedy}")


def require_param_dtypes(params, dtype, remedy: str) -> None:
    """Refuse a float field of the dataclass ``params`` whose dtype is not the state's ``dtype`` (the step's scan
    carry would change type).  Python numbers and weakly typed arrays take the state's dtype and pass."""
    dtype = jnp.dtype(dtype)
    for name in [f.name for f in dataclasses.fields(params)]:
        value = getattr(params, name)
        if not hasattr(value, "dtype") or getattr(value, "weak_type", False) or not jnp.issubdtype(value.dtype, jnp.floating):
            continue
        got = jnp.dtype(jax.dtypes.canonicalize_dtype(value.dtype))
        if got != dtype:
            raise ParameterError(f"params.{name} must have the state's dtype {dtype.name}; got {got.name}: {remedy}")


def safe_sqrt(x: jax.Array, mask: jax.Array | None = None) -> jax.Array:
    """sqrt(x) where ``mask`` (default ``x > 0``), else 0, with finite derivatives everywhere.

    d sqrt(x)/dx is infinite at 0 and inf * 0 = NaN would poison forward- and reverse-mode derivatives;
    the masked branch never evaluates sqrt at 0.
    """
    mask = x > 0 if mask is None else mask
    return jnp.where(mask, jnp.sqrt(jnp.where(mask, x, 1.0)), 0.0)
