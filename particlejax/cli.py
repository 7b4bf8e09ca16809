"""Command line: a thin layer over the library (``particlejax --help``)."""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from particlejax.core.validation import ParameterError, SimulationError, check_out_dir, check_output_file


def _cmd_demo(args) -> int:
    check_out_dir(args.out, "--out")  # before anything runs: an existing file raised FileExistsError
    out = Path(args.out)
    if args.settle:
        if args.quick:  # it was ignored: the full settling scene ran
            raise ParameterError("--quick shortens the calibration demo; it does not apply to --settle (the settling scene "
                                 "runs as written: use `particlejax run SCENE.toml` with fewer steps)")
        return _run_scene_text(_default_scene(), out, args.progress)
    from particlejax.calibrate.demo import run_demo

    t0 = time.perf_counter()
    summary = run_demo(str(out), quick=args.quick, progress=args.progress)
    print(f"demo finished in {time.perf_counter() - t0:.1f} s; outputs in {out.resolve()}")
    for key, value in summary.items():
        if isinstance(value, str) and (value.endswith(".png") or value.endswith(".h5") or value.endswith(".csv")):
            print(f"  {key}: {value}")
    return 0


def _default_scene() -> str:
    from particlejax.dem.scene import DEFAULT_SCENE

    return DEFAULT_SCENE


def _run_scene_text(text: str, out: Path, progress) -> int:
    from particlejax.dem.scene import load_scene_text, run_scene

    scene = load_scene_text(text)
    print(f"{scene.title}: {scene.state.n_particles} particles, {scene.steps} steps of dt = {float(scene.state.dt):.3g}")
    summary = run_scene(scene, out, progress=progress)
    print(f"simulated {summary['time']:.3g} time units in {summary['wall_time']:.1f} s; mean height {summary['mean_height']:.4g}, "
          f"max speed {summary['max_speed']:.3g}")
    print(f"trajectory (H5MD): {summary['h5md']}\npicture: {summary['png']}")
    return 0


def _cmd_run(args) -> int:
    check_out_dir(args.out, "--out")
    path = Path(args.scene)
    try:
        text = path.read_bytes().decode("utf-8")  # TOML is UTF-8 (read_text used the locale's encoding)
    except OSError as exc:
        raise ParameterError(f"cannot read scene file {path}: {exc.strerror}") from None
    except UnicodeDecodeError:  # an .h5 given by mistake: a raw traceback before
        raise ParameterError(f"scene file {path} is not UTF-8 text (a TOML scene file)") from None
    return _run_scene_text(text, Path(args.out), args.progress)


def _cmd_verify(args) -> int:
    from particlejax.core.verify import METHODS, format_table, run_cases, write_json

    methods = args.methods or list(METHODS)
    for m in methods:
        if m not in METHODS:
            raise ParameterError(f"method must be one of {', '.join(METHODS)}; got {m!r}")
    if args.json:  # before the cases run (minutes at full size), not after: a directory crashed the final write
        check_output_file("--json", args.json)
    t0 = time.perf_counter()
    done: list = []  # the rows of the finished cases, kept if the run is interrupted

    def report(index, total, case, case_rows, seconds):
        done.extend(case_rows)
        bad = sum(not r.passed for r in case_rows)
        print(f"[{index}/{total}] {case.method} {case.name}: {len(case_rows)} rows, {bad} failed ({seconds:.0f} s)",
              file=sys.stderr, flush=True)

    interrupted = False
    try:
        rows = run_cases(methods, size=args.size, case_filter=args.case, progress=report)
    except KeyboardInterrupt:
        rows, interrupted = done, True
    print(format_table(rows))
    failed = [r for r in rows if not r.passed]
    print(f"\n{len(rows) - len(failed)} passed, {len(failed)} failed ({time.perf_counter() - t0:.0f} s, size {args.size})"
          + (": INTERRUPTED, the rows of the finished cases only" if interrupted else ""))
    if args.json:
        write_json(rows, args.json)
        print(f"wrote {args.json}")
    if interrupted:
        return 130
    if not rows:
        print("no verification case matched", file=sys.stderr)
        return 1
    return 1 if failed else 0


def _cmd_sweep(args) -> int:
    from particlejax.calibrate.sweep import main_from_toml

    return main_from_toml(args.config, dry_run=args.dry_run)


def _cmd_xdmf(args) -> int:
    from particlejax.core.io import write_xdmf

    print(write_xdmf(args.h5md))
    return 0


def _bench_names() -> list[str]:
    import pkgutil

    try:
        import particlejax.bench as bench
    except ImportError:
        return []
    return sorted(m.name for m in pkgutil.iter_modules(bench.__path__) if not m.name.startswith("_"))


def _cmd_bench(args) -> int:
    import importlib

    names = _bench_names()
    if args.name not in names:
        raise ParameterError(f"unknown benchmark {args.name!r}; available: {', '.join(names) or 'none'}")
    module = importlib.import_module(f"particlejax.bench.{args.name}")
    return int(module.main(args.args) or 0)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="particlejax", description="Differentiable particle simulation in JAX (DEM, SPH, LBM, MD).")
    sub = parser.add_subparsers(dest="command", required=True)

    def progress_flags(p):
        p.add_argument("--progress", dest="progress", action="store_true", default=None, help="always show a progress bar")
        p.add_argument("--no-progress", dest="progress", action="store_false", help="never show a progress bar")

    demo = sub.add_parser("demo", help="the main job: calibrate DEM parameters against a shipped target curve")
    demo.add_argument("--out", default="demo_output", help="output folder (default: demo_output)")
    demo.add_argument("--quick", action="store_true", help="a smaller, faster calibration (for smoke tests)")
    demo.add_argument("--settle", action="store_true", help="instead: run the built-in DEM settling scene")
    progress_flags(demo)
    demo.set_defaults(func=_cmd_demo)

    run = sub.add_parser("run", help="run a TOML scene file (see particlejax.dem.scene) to H5MD + PNG")
    run.add_argument("scene")
    run.add_argument("--out", default="out", help="output folder (default: out)")
    progress_flags(run)
    run.set_defaults(func=_cmd_run)

    verify = sub.add_parser("verify", help="run the verification cases against analytical and published references")
    verify.add_argument("methods", nargs="*", help="dem, sph, lbm, md, calibrate (default: all)")
    verify.add_argument("--json", help="also write the rows as JSON")
    verify.add_argument("--size", choices=("full", "small"), default="full",
                        help="full: the published cases at full resolution (default; minutes per method); "
                             "small: the reduced sizes the tests run")
    verify.add_argument("--case", help="only cases whose name contains this text")
    verify.set_defaults(func=_cmd_verify)

    sweep = sub.add_parser("sweep", help="batched parameter sweep from a TOML config (see particlejax.calibrate.sweep)")
    sweep.add_argument("config")
    sweep.add_argument("--dry-run", action="store_true",
                       help="check the config and every design point (as the sweep would), print the plan, run nothing")
    sweep.set_defaults(func=_cmd_sweep)

    bench = sub.add_parser("bench", help="run a packaged benchmark (e.g. tradeoff); pass its options after the name")
    bench.add_argument("name", help="benchmark name (particlejax.bench.<name>)")
    bench.add_argument("args", nargs=argparse.REMAINDER, help="options passed to the benchmark")
    bench.set_defaults(func=_cmd_bench)

    xdmf = sub.add_parser("xdmf", help="(re)write the XDMF sidecar of an H5MD file so ParaView opens it")
    xdmf.add_argument("h5md")
    xdmf.set_defaults(func=_cmd_xdmf)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except (ParameterError, SimulationError) as exc:
        print(f"particlejax {args.command}: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
