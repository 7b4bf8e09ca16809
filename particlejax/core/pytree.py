"""Frozen-dataclass pytrees with static fields (Equinox/Brax style, no extra dependency).

A field declared with :func:`static_field` is part of the tree *structure*
(hashed into the jit cache: shapes, feature switches, callables); every other
field is a leaf (arrays, differentiable parameters).  Changing a static field
retraces; changing a leaf does not.
"""

from __future__ import annotations

import dataclasses
from typing import Any, TypeVar

import jax
import jax.numpy as jnp
import numpy as np

T = TypeVar("T")


def static_field(default: Any = dataclasses.MISSING, **kwargs: Any) -> Any:
    """A dataclass field that is static metadata of the pytree (not a leaf)."""
    metadata = dict(kwargs.pop("metadata", {}) or {})
    metadata["static"] = True
    if default is dataclasses.MISSING:
        return dataclasses.field(metadata=metadata, **kwargs)
    return dataclasses.field(default=default, metadata=metadata, **kwargs)


def pytree_dataclass(cls: type[T]) -> type[T]:
    """Decorate ``cls`` as a frozen dataclass registered as a JAX pytree."""
    cls = dataclasses.dataclass(frozen=True)(cls)
    fields = dataclasses.fields(cls)
    data = [f.name for f in fields if not f.metadata.get("static", False)]
    meta = [f.name for f in fields if f.metadata.get("static", False)]
    return jax.tree_util.register_dataclass(cls, data_fields=data, meta_fields=meta)


def replace(obj: T, **changes: Any) -> T:
    """``dataclasses.replace`` that reads well at call sites."""
    return dataclasses.replace(obj, **changes)


def fit_buffer_widths(template: Any, shapes: list[tuple[int, ...]]) -> Any:
    """``template`` with its buffers at the widths ``shapes`` of a checkpoint's leaves (flattening order).

    A leaf whose saved shape differs from the template's in the last axis only (a neighbour table
    ``(N, width)``, a mesh candidate table, the contact history kept per slot) becomes zeros of the
    saved shape, and every neighbour list's static ``max_occupancy`` is set to its table's width.
    Other differences (another particle count) are left for the caller's shape check to report.
    The values do not matter: the saved leaves replace them.  The DEM, clump, SPH and MD states take it as
    their ``fit_checkpoint`` (what :func:`particlejax.core.io.read_checkpoint_into` calls).  Replaying ``reallocated()`` from the template could not find
    the width: the runner grew the tables to what the positions of the overflowing chunk needed.
    """
    leaves, treedef = jax.tree_util.tree_flatten(template)

    def fitted(leaf, shape):
        have, dtype = tuple(np.shape(leaf)), getattr(leaf, "dtype", None)
        if dtype is None or jax.dtypes.issubdtype(dtype, jax.dtypes.prng_key):
            return leaf
        if len(have) == len(shape) and have and have[:-1] == shape[:-1] and have[-1] != shape[-1]:
            return jnp.zeros(shape, leaf.dtype)
        return leaf

    state = jax.tree_util.tree_unflatten(treedef, [fitted(l, s) for l, s in zip(leaves, shapes)])

    def is_table(node):  # a jax-md NeighborList (duck-typed: importing jax_md here costs seconds)
        return hasattr(node, "max_occupancy") and hasattr(node, "idx") and dataclasses.is_dataclass(node)

    def widened(node):
        if is_table(node) and node.idx is not None and np.ndim(node.idx) == 2:
            return dataclasses.replace(node, max_occupancy=int(np.shape(node.idx)[1]))
        return node

    return jax.tree_util.tree_map(widened, state, is_leaf=is_table)
