"""Is the neighbour gather's transpose (a scatter-add) what makes the DEM gradient expensive?

    taskset -c 0 python benchmarks/gather_transpose.py [--json benchmarks/results/gather_transpose_1core.json]

The DEM pair kernel gathers 9 per-particle columns (position, velocity, spin) through the neighbour
table, ``v[:, j]`` with ``j`` of shape (N, M).  Reverse mode turns each gather into a scatter-add, which
is serial on a CPU.  The alternative (docs/calibration.md): a ``custom_vjp`` whose backward is a gather
over the reverse slots of a symmetric table.  This script times both in the DEM's shapes
(N = 200, M = 16, 9 columns, 1000 scanned steps): forward vs gradient loop, plain vs custom.
"""

import argparse
import functools
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from _calib_common import machine, write_json

RESULTS = Path(__file__).resolve().parent / "results"


def symmetric_table(n: int, capacity: int, seed: int = 0) -> np.ndarray:
    """Neighbour table of random points within distance 1 (both directions listed), padded with n."""
    rng = np.random.default_rng(seed)
    pos = rng.uniform(0, 5.0 * (n / 200) ** (1 / 3), (n, 3))  # ~5 partners each, like a dense packing's contacts
    d = np.linalg.norm(pos[:, None] - pos[None], axis=-1)
    np.fill_diagonal(d, np.inf)
    rows = [np.flatnonzero(r < 1.0) for r in d]
    most = max(len(r) for r in rows)
    if most > capacity:
        raise ValueError(f"capacity must be >= {most} (the most partners of a point) for a symmetric table; got {capacity}")
    idx = np.full((n, capacity), n, np.int32)
    for i, r in enumerate(rows):
        idx[i, : len(r)] = r
    return idx


def plain_gather(values, idx):
    """values[:, idx] with the sentinel n clamped (the DEM kernel's gather; its transpose is a scatter-add)."""
    return values[:, jnp.minimum(idx, values.shape[1] - 1)]


@jax.custom_vjp
def take_partners(values, idx):
    """:func:`plain_gather` with the backward by reverse slots (needs a symmetric table)."""
    return plain_gather(values, idx)


def _take_fwd(values, idx):
    return take_partners(values, idx), idx


def _take_bwd(idx, g):
    n = idx.shape[0]
    partner = jnp.minimum(idx, n - 1)
    # slot of p in the row of its k-th partner: idx[idx[p, k], reverse[p, k]] == p
    reverse = jnp.argmax(idx[partner] == jnp.arange(n, dtype=idx.dtype)[:, None, None], axis=-1)
    return jnp.sum(jnp.where(idx < n, g[:, partner, reverse], 0.0), -1), None


take_partners.defvjp(_take_fwd, _take_bwd)


def pair_energy(values, idx, gather):
    n = idx.shape[0]
    vj = gather(values, idx)
    return jnp.sum(jnp.where(idx < n, jnp.sin(vj - values[:, :, None]) ** 2, 0.0))


def timed(fn, args, repeats=3):
    jax.block_until_ready(fn(*args))
    best = np.inf
    for _ in range(repeats):
        t = time.perf_counter()
        jax.block_until_ready(fn(*args))
        best = min(best, time.perf_counter() - t)
    return best


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--n", type=int, default=200)
    ap.add_argument("--capacity", type=int, default=16)
    ap.add_argument("--steps", type=int, default=1000)
    ap.add_argument("--json", default=str(RESULTS / "gather_transpose.json"))
    args = ap.parse_args()
    idx = jnp.asarray(symmetric_table(args.n, args.capacity))
    values = jnp.asarray(np.random.default_rng(1).normal(size=(9, args.n)), jnp.float32)
    rows = []
    grads = {}
    for name, gather in (("plain (scatter-add transpose)", plain_gather), ("custom_vjp (gather transpose)", take_partners)):
        energy = functools.partial(pair_energy, gather=gather)

        # the table is an argument, not a closure constant: XLA would fold the reverse slots at compile time
        def forward(v, table, e=energy):
            return jax.lax.scan(lambda c, _: (c + 1e-3 * e(c, table), None), v, None, length=args.steps)[0]

        def gradient(v, table, e=energy):
            return jax.lax.scan(lambda c, _: (c + 1e-3 * jax.grad(e)(c, table), None), v, None, length=args.steps)[0]

        tf = timed(jax.jit(forward), (values, idx))
        tg = timed(jax.jit(gradient), (values, idx))
        grads[name] = np.asarray(jax.jit(jax.grad(energy))(values, idx))
        rows.append({"variant": name, "forward_s": tf, "gradient_loop_s": tg, "ratio": tg / tf})
        print(f"{name:32s} forward {tf * 1e3:8.1f} ms   gradient loop {tg * 1e3:8.1f} ms   ratio {tg / tf:5.2f}")
    a, b = grads.values()
    same = bool(np.allclose(a, b, rtol=1e-5, atol=1e-5))
    print(f"same gradient: {same}")
    write_json(args.json, {"benchmark": "gather_transpose", "n": args.n, "capacity": args.capacity, "columns": 9,
                           "steps": args.steps, "rows": rows, "same_gradient": same, "machine": machine()})


if __name__ == "__main__":
    main()
