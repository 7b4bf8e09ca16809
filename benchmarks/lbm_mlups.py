"""D2Q9 lattice Boltzmann throughput: million lattice updates per second (MLUPS) vs the bandwidth bound.

    python benchmarks/lbm_mlups.py [--json PATH] [--sizes 256 1024 2048] [--no-pin]

For each lattice size and precision: periodic BGK step of ``particlejax.lbm``
(fused collide + stream, populations as nine planes, shifted storage), timed
over a jitted ``fori_loop``.  The bandwidth bound is copy bandwidth / bytes per
cell update (9 populations read + written: 72 B float32, 144 B float64), with
the copy bandwidth measured here by ``numpy.copyto`` of a 512 MB array.  The
columns loops / B/cell / GB/s / bnd@HLO read XLA's optimised HLO of one step:
lattice-sized loops per step, the bytes they read + write per cell, the
bandwidth that implies at the measured speed, and the bound that traffic
allows at the copy bandwidth (why the 72 B/cell bound is out of reach).  Also
timed: a naive stacked ``(9, ny, nx)`` + ``jnp.roll`` step (the layout XLA
handles worst), and XLB when importable (``pip install xlb 'warp-lang==1.11.1'``
in a separate venv, run this script with that venv's python).  The native
columns time the fused C++ kernel (``particlejax.lbm.native``, XLA FFI, built
with g++ on first use): "native" = ``native.advance`` (all the timed steps in
one call), "nat/step" = ``lbm.step`` with ``backend="native"`` inside a
``fori_loop`` (one kernel call per step, what ``lbm.run`` does); the kernel
uses one OpenMP thread per core the process may run on.  By default the
whole table is measured twice: with the process's cores, and pinned to one
core (``taskset -c 0``, a child process).  Timings are never asserted.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import time

import numpy as np

NOTE = ("shared 2-core machine (4 engineers working on it at the same time), other jobs running: figures are noisy "
        "(best of repeats); the 2-core native rows suffer most (an OpenMP step waits for its slowest thread)")


def copy_bandwidth(nbytes: int = 512 * 2**20, repeats: int = 5) -> float:
    """Read + write bytes per second of numpy.copyto on float32 arrays (best of repeats)."""
    src = np.ones(nbytes // 4, np.float32)
    dst = np.empty_like(src)
    np.copyto(dst, src)
    best = np.inf
    for _ in range(repeats):
        t = time.perf_counter()
        np.copyto(dst, src)
        best = min(best, time.perf_counter() - t)
    return 2 * nbytes / best


def _time_steps(run, state, n_cells: int, n_steps: int, repeats: int = 2) -> float:
    import jax

    out = run(state)
    jax.block_until_ready(out)  # compile + warm
    best = np.inf
    for _ in range(repeats):
        t = time.perf_counter()
        out = run(out)
        jax.block_until_ready(out)
        best = min(best, time.perf_counter() - t)
    return n_cells * n_steps / best / 1e6


_BYTES = {"f32": 4, "f64": 8, "pred": 1, "s32": 4, "s64": 8, "u32": 4}
_PASS_OPS = ("fusion", "copy", "concatenate", "dynamic-update-slice", "reduce", "select", "add", "multiply")


def hlo_traffic(hlo_text: str, n_cells: int) -> dict:
    """Memory traffic of one step read off XLA's optimised HLO (the ENTRY computation of a jitted step).

    Every top-level fusion / copy / concatenate is one loop over memory: it reads
    its operands and writes its outputs.  Returns the number of such lattice-sized
    loops, the bytes they move per cell (each operand counted once per loop, as
    if caches held nothing between loops) and the outputs of the largest fusion.
    """
    import re

    entry = hlo_text[hlo_text.index("ENTRY"):]
    shapes: dict[str, int] = {}
    loops, bytes_moved, widest = 0, 0, 0
    for line in entry.splitlines():
        m = re.match(r"\s*(?:ROOT )?%(\S+) = (.+?) ([a-z\-]+)\((.*)", line)
        if not m:
            continue
        name, shape, op, rest = m.groups()
        arrays = re.findall(r"(f32|f64|pred|s32|s64|u32)\[([\d,]*)\]", shape)
        size = sum(_BYTES[t] * int(np.prod([int(d) for d in dims.split(",") if d] or [1])) for t, dims in arrays)
        shapes[name] = size
        if op not in _PASS_OPS or size < n_cells:  # scalars and edge strips are not lattice passes
            continue
        args = rest.split(")")[0]
        read = sum(shapes.get(a, 0) for a in re.findall(r"%([\w.\-]+)", args))
        loops += 1
        bytes_moved += read + size
        widest = max(widest, len(arrays))
    return {"lattice_loops": loops, "bytes_per_cell": bytes_moved / n_cells, "max_outputs_per_loop": widest}


def particlejax_traffic(n: int, dtype: str) -> dict:
    import jax

    from particlejax import lbm
    from particlejax.core import precision

    with precision(dtype):
        geo = lbm.make_geometry((n, n))
        state = lbm.init(geo, 1.0, (0.01, 0.0))
        params = lbm.make_params(0.8)
        return hlo_traffic(jax.jit(lbm.step).lower(state, params).compile().as_text(), n * n)


def particlejax_mlups(n: int, dtype: str, n_steps: int) -> float:
    import jax

    from particlejax import lbm
    from particlejax.core import precision

    with precision(dtype):
        geo = lbm.make_geometry((n, n))
        rng = np.random.default_rng(0)
        state = lbm.init(geo, 1.0, 0.01 * rng.standard_normal((n, n, 2)))
        params = lbm.make_params(0.8)
        run = jax.jit(lambda s: jax.lax.fori_loop(0, n_steps, lambda _, x: lbm.step(x, params), s))
        return _time_steps(run, state, n * n, n_steps)


def native_mlups(n: int, dtype: str, n_steps: int, per_call: bool) -> float | None:
    """The fused C++ kernel: all steps in one call (per_call=False) or one call per step in a fori_loop."""
    import jax

    from particlejax import lbm
    from particlejax.core import precision
    from particlejax.lbm import native

    if not native.available():
        return None
    with precision(dtype):
        geo = lbm.make_geometry((n, n))
        rng = np.random.default_rng(0)
        state = lbm.init(geo, 1.0, 0.01 * rng.standard_normal((n, n, 2)))
        params = lbm.make_params(0.8, backend="native")
        if per_call:
            run = jax.jit(lambda s: jax.lax.fori_loop(0, n_steps, lambda _, x: lbm.step(x, params), s), donate_argnums=0)
        else:
            run = jax.jit(lambda s: native.advance(s, params, n_steps), donate_argnums=0)
        return _time_steps(run, state, n * n, n_steps, repeats=3)


def native_threads(n: int) -> int | None:
    from particlejax.lbm import native

    return native.threads((n, n)) if native.available() else None


def naive_mlups(n: int, dtype: str, n_steps: int) -> float:
    """Stacked (9, ny, nx) populations, jnp.roll streaming, BGK: the straightforward JAX version."""
    import jax
    import jax.numpy as jnp

    from particlejax.core import precision
    from particlejax.lbm import lattice as L

    ex, ey, w = jnp.array(L.EX), jnp.array(L.EY), jnp.array(L.WEIGHTS)

    def step(f):
        rho = f.sum(0)
        ux = jnp.einsum("i,iyx->yx", ex.astype(f.dtype), f) / rho
        uy = jnp.einsum("i,iyx->yx", ey.astype(f.dtype), f) / rho
        eu = ex[:, None, None] * ux + ey[:, None, None] * uy
        feq = w[:, None, None] * rho * (1 + 3 * eu + 4.5 * eu**2 - 1.5 * (ux**2 + uy**2))
        post = f + (feq - f) / 0.8
        return jnp.stack([jnp.roll(post[i], (L.EY[i], L.EX[i]), (0, 1)) for i in range(9)])

    with precision(dtype):
        f = jnp.broadcast_to(w[:, None, None], (9, n, n)).astype(jnp.zeros(()).dtype) * 1.0
        run = jax.jit(lambda s: jax.lax.fori_loop(0, n_steps, lambda _, x: step(x), s))
        return _time_steps(run, f, n * n, n_steps)


def xlb_mlups(n: int, dtype: str, n_steps: int) -> float | None:
    """XLB (JAX backend) periodic BGK D2Q9 of the same size, if xlb is importable."""
    try:
        import xlb  # noqa: F401
        from xlb.compute_backend import ComputeBackend
        from xlb.grid import grid_factory
        from xlb.operator.stepper import IncompressibleNavierStokesStepper
        from xlb.precision_policy import PrecisionPolicy
    except Exception:
        return None
    import jax

    policy = PrecisionPolicy.FP32FP32 if dtype == "float32" else PrecisionPolicy.FP64FP64
    backend = ComputeBackend.JAX
    velocity_set = xlb.velocity_set.D2Q9(precision_policy=policy, compute_backend=backend)
    xlb.init(velocity_set=velocity_set, default_backend=backend, default_precision_policy=policy)
    grid = grid_factory((n, n), compute_backend=backend)
    stepper = IncompressibleNavierStokesStepper(grid=grid, boundary_conditions=[], collision_type="BGK")
    f0, f1, bc_mask, missing_mask = stepper.prepare_fields()
    omega = 1.0 / 0.8

    def run(fs):
        def body(i, carry):
            a, b = carry
            a, b = stepper(a, b, bc_mask, missing_mask, omega, i)  # returns (f_0, f_1 = new)
            return b, a

        return jax.lax.fori_loop(0, n_steps, body, fs)

    return _time_steps(jax.jit(run), (f0, f1), n * n, n_steps)


def measure(sizes, dtypes, bandwidth=None) -> list[dict]:
    rows = []
    bw = bandwidth or copy_bandwidth()
    for dtype in dtypes:
        bytes_per_cell = 72 if dtype == "float32" else 144
        bound = bw / bytes_per_cell / 1e6
        for n in sizes:
            n_steps = max(2, int(6e6 / (n * n)))  # ~6 M cell updates per timing
            row = {"size": n, "dtype": dtype, "steps": n_steps, "copy_GBps": bw / 1e9, "bound_MLUPS": bound}
            row["particlejax_MLUPS"] = particlejax_mlups(n, dtype, n_steps)
            row["fraction_of_bound"] = row["particlejax_MLUPS"] / bound
            # what XLA emits: loops over the lattice per step, bytes they move per cell, and the
            # bandwidth that traffic implies at the measured speed (vs the copy bandwidth)
            row.update(particlejax_traffic(n, dtype))
            row["achieved_GBps"] = row["particlejax_MLUPS"] * 1e6 * row["bytes_per_cell"] / 1e9
            row["bound_at_emitted_traffic_MLUPS"] = bw / row["bytes_per_cell"] / 1e6
            # the native kernel is ~5x faster: more steps per timing (~30 M cell updates)
            nat_steps = max(4, int(3e7 / (n * n)))
            row["native_steps"] = nat_steps
            row["native_threads"] = native_threads(n)
            row["native_MLUPS"] = native_mlups(n, dtype, nat_steps, per_call=False)
            row["native_per_step_call_MLUPS"] = native_mlups(n, dtype, nat_steps, per_call=True)
            row["native_fraction_of_bound"] = row["native_MLUPS"] / bound if row["native_MLUPS"] else None
            row["native_vs_xla"] = row["native_MLUPS"] / row["particlejax_MLUPS"] if row["native_MLUPS"] else None
            row["naive_roll_MLUPS"] = naive_mlups(n, dtype, n_steps) if n <= 1024 else None
            x = xlb_mlups(n, dtype, n_steps)
            row["xlb_MLUPS"] = x
            row["ratio_vs_xlb"] = row["particlejax_MLUPS"] / x if x else None
            row["native_vs_xlb"] = row["native_MLUPS"] / x if (x and row["native_MLUPS"]) else None
            rows.append(row)
            print(_line(row), flush=True)
    return rows


def _line(r: dict) -> str:
    f = lambda v: "-" if v is None else f"{v:.1f}"  # noqa: E731
    return (
        f"{r['size']:>6}^2 {r['dtype']:>8} {f(r['particlejax_MLUPS']):>8} {f(r['bound_MLUPS']):>7} "
        f"{100 * r['fraction_of_bound']:>6.1f}% {f(r['naive_roll_MLUPS']):>8} {f(r['xlb_MLUPS']):>7} {f(r['ratio_vs_xlb']):>6}"
        f" {r['lattice_loops']:>5} {r['bytes_per_cell']:>6.0f} {f(r['achieved_GBps']):>6} {f(r['bound_at_emitted_traffic_MLUPS']):>7}"
        f" {f(r['native_MLUPS']):>7} {pct(r['native_fraction_of_bound']):>7} {f(r['native_per_step_call_MLUPS']):>8}"
        f" {f(r['native_vs_xlb']):>7} {r['native_threads'] or '-':>3}"
    )


def pct(v) -> str:
    return "-" if v is None else f"{100 * v:.1f}%"


HEADER = (f"{'lattice':>8} {'dtype':>8} {'MLUPS':>8} {'bound':>7} {'of bnd':>7} {'naive':>8} {'XLB':>7} {'ratio':>6}"
          f" {'loops':>5} {'B/cell':>6} {'GB/s':>6} {'bnd@HLO':>7}"
          f" {'native':>7} {'of bnd':>7} {'nat/step':>8} {'nat/XLB':>7} {'thr':>3}")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    here = os.path.dirname(os.path.abspath(__file__))
    ap.add_argument("--json", default=os.path.join(here, "results", "lbm_mlups.json"))
    ap.add_argument("--sizes", type=int, nargs="+", default=[256, 1024, 2048])
    ap.add_argument("--dtypes", nargs="+", default=["float32", "float64"])
    ap.add_argument("--no-pin", action="store_true", help="skip the pinned 1-core repeat")
    ap.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--bandwidth", type=float, default=None, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)

    cores = len(os.sched_getaffinity(0))
    print(f"# particlejax LBM D2Q9 MLUPS; {cores} core(s); {platform.processor() or platform.machine()}; {NOTE}")
    print(HEADER)
    rows = measure(args.sizes, args.dtypes, args.bandwidth)
    for r in rows:
        r["cores"] = cores
    if args.child:
        json.dump(rows, sys.stdout if args.json == "-" else open(args.json, "w"))
        return 0
    if not args.no_pin and cores > 1:
        tmp = args.json + ".1core.tmp"
        print("# pinned to one core (taskset -c 0):")
        # the copy bandwidth is measured once (pinned: numpy.copyto is single-threaded anyway)
        cmd = ["taskset", "-c", "0", sys.executable, os.path.abspath(__file__), "--child", "--json", tmp, "--bandwidth", str(rows[0]["copy_GBps"] * 1e9), "--sizes", *map(str, args.sizes), "--dtypes", *args.dtypes]
        res = subprocess.run(cmd, capture_output=True, text=True)
        lines = [ln for ln in res.stdout.splitlines() if not ln.startswith("#") and not ln.startswith(HEADER[:8])]
        print(HEADER)
        print("\n".join(lines))
        if res.returncode == 0 and os.path.exists(tmp):
            rows += json.load(open(tmp))
            os.remove(tmp)
        else:
            print(res.stderr[-2000:], file=sys.stderr)
    os.makedirs(os.path.dirname(os.path.abspath(args.json)), exist_ok=True)
    with open(args.json, "w") as fh:
        json.dump({"note": NOTE, "rows": rows}, fh, indent=2)
    print(f"# wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
