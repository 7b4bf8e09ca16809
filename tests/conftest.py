"""Shared test configuration: nothing global is changed here (precision is scoped per test).

``pytest --compile-report`` prints where each test's time goes: XLA backend compilation, tracing
(jaxpr) and lowering (StableHLO) seconds and the number of compiled programs, from JAX's own
``jax.monitoring`` duration events.  On a 2-core CPU most of the suite's time is compilation, not
simulation; this is how to see which tests to make cheaper.  Works with ``-n 3`` (the numbers
travel in each report's ``user_properties``).  Off by default: nothing is registered.

The xdist workers share one persistent XLA compilation cache for the session (a temporary directory, removed
at the end): the same DEM/SPH/LBM/MD programs are otherwise compiled once in each worker, and backend
compilation is most of the suite's time.  Only backend compilation is skipped (tracing and lowering still
run), and only for programs whose HLO, options and backend match exactly.  A ``JAX_COMPILATION_CACHE_DIR``
already in the environment is used as it is (and kept); ``JAX_COMPILATION_CACHE_DIR=`` (empty) turns it off.
"""

import collections
import os
import shutil
import sys
import tempfile

import pytest

_CACHE_ENV = "JAX_COMPILATION_CACHE_DIR"
_MIN_COMPILE_ENV = "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"
_created_cache = []  # the directory this (controller) process made, removed at unconfigure

_EVENTS = {
    "/jax/core/compile/backend_compile_duration": "compile",
    "/jax/core/compile/jaxpr_trace_duration": "trace",
    "/jax/core/compile/jaxpr_to_mlir_module_duration": "lower",
}


def pytest_addoption(parser):
    parser.addoption("--compile-report", action="store_true", default=False,
                     help="print per-test XLA compile / trace / lower seconds and compiled-program counts")


def pytest_configure(config):
    if not hasattr(config, "workerinput") and _CACHE_ENV not in os.environ:
        # set before jax is imported (workers and subprocesses inherit the environment and read it at import)
        path = tempfile.mkdtemp(prefix="particlejax-test-xla-cache-")
        _created_cache.append(path)
        os.environ[_CACHE_ENV] = path
        os.environ.setdefault(_MIN_COMPILE_ENV, "0.2")  # default 1 s: most of the suite's programs take less
        if "jax" in sys.modules:  # imported already (a plugin): the environment was read before it was set
            import jax

            jax.config.update("jax_compilation_cache_dir", path)
            jax.config.update("jax_persistent_cache_min_compile_time_secs", float(os.environ[_MIN_COMPILE_ENV]))
    if config.getoption("--compile-report"):
        config.pluginmanager.register(_CompileReport(), "compile_report")


def pytest_unconfigure(config):
    while _created_cache:
        shutil.rmtree(_created_cache.pop(), ignore_errors=True)


class _CompileReport:
    """The hooks of ``--compile-report``, registered only when it is given (workers and controller alike)."""

    def __init__(self):
        import jax.monitoring

        self.active = {}  # the running test's totals (one test at a time per process)
        self.rows = {}  # the controller's table: nodeid -> totals
        jax.monitoring.register_event_duration_secs_listener(self._listener)

    def _listener(self, event, duration, **_):
        key = _EVENTS.get(event)
        if key is not None:
            self.active[key] = self.active.get(key, 0.0) + duration
            if key == "compile":
                self.active["programs"] = self.active.get("programs", 0) + 1

    def pytest_runtest_setup(self, item):
        self.active.clear()

    @pytest.hookimpl(hookwrapper=True)
    def pytest_runtest_makereport(self, item, call):
        if call.when == "teardown":
            item.user_properties.append(("compile_report", dict(self.active)))
        yield

    def pytest_runtest_logreport(self, report):
        row = self.rows.setdefault(report.nodeid, collections.defaultdict(float))
        if report.when in ("setup", "call"):
            row["wall"] += report.duration
        if report.when == "teardown":
            for name, value in report.user_properties:
                if name == "compile_report":
                    for k, v in value.items():
                        row[k] += v

    def pytest_terminal_summary(self, terminalreporter):
        rows = sorted(self.rows.items(), key=lambda kv: -kv[1]["wall"])
        total = collections.defaultdict(float)
        for _, r in rows:
            for k, v in r.items():
                total[k] += v
        write = terminalreporter.write_line
        write("")
        write("compile report (seconds summed over workers; compile = XLA backend, trace = jaxpr, lower = StableHLO)")
        write(f"{'wall':>8} {'compile':>8} {'trace':>7} {'lower':>7} {'programs':>8}  test")
        for nodeid, r in rows[:30]:
            write(f"{r['wall']:8.1f} {r['compile']:8.1f} {r['trace']:7.1f} {r['lower']:7.1f} {int(r['programs']):8d}  {nodeid}")
        write(f"{total['wall']:8.1f} {total['compile']:8.1f} {total['trace']:7.1f} {total['lower']:7.1f} "
              f"{int(total['programs']):8d}  all {len(rows)} tests")
