"""The shipped scripts (examples/, calibration/, benchmarks/) still match the library they call.

Running them is too slow for the suite (each compiles its own programs; `particlejax verify` and the
calibration recovery tests cover their physics), so two cheap checks catch what a refactor breaks:
every name a script imports from particlejax (or from a sibling script) exists, including imports
inside functions; and every command-line script parses ``--help`` (its module-level code up to the
argument parser runs, and its parser is well formed).
"""

import ast
import importlib
import os
import pathlib
import subprocess
import sys


ROOT = pathlib.Path(__file__).resolve().parents[1]
SCRIPT_DIRS = ("examples", "calibration", "benchmarks")
SCRIPTS = sorted(p for d in SCRIPT_DIRS for p in (ROOT / d).glob("*.py"))


def _rel(path: pathlib.Path) -> str:
    return str(path.relative_to(ROOT)) if path.is_relative_to(ROOT) else path.name


def _imports(path: pathlib.Path):
    """(line, module, name or None) of each import in the script, at any depth."""
    nodes = ast.walk(ast.parse(path.read_text(), filename=str(path)))
    for node in sorted((n for n in nodes if isinstance(n, (ast.Import, ast.ImportFrom))), key=lambda n: n.lineno):
        if isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            for alias in node.names:
                yield node.lineno, node.module, alias.name
        elif isinstance(node, ast.Import):
            for alias in node.names:
                yield node.lineno, alias.name, None


def _unresolved(path: pathlib.Path) -> list[str]:
    """The imports of particlejax or of a sibling script that do not resolve."""
    siblings = {p.stem for p in path.parent.glob("*.py")}
    missing = []
    for line, module, name in _imports(path):
        top = module.split(".")[0]
        if top != "particlejax" and top not in siblings:
            continue
        where = f"{_rel(path)}:{line}: "
        try:
            mod = importlib.import_module(module)
        except ImportError as err:
            missing.append(f"{where}import {module} ({err})")
            continue
        if name is None or name == "*" or hasattr(mod, name):
            continue
        try:  # `from package import submodule`
            importlib.import_module(f"{module}.{name}")
        except ImportError:
            missing.append(f"{where}from {module} import {name}: {module} has no {name!r}")
    return missing


def test_script_list_is_not_empty():
    assert len([p for p in SCRIPTS if p.parent.name == "examples"]) >= 10
    assert any(p.parent.name == "calibration" for p in SCRIPTS)
    assert any(p.parent.name == "benchmarks" for p in SCRIPTS)


def test_every_name_a_script_imports_exists(monkeypatch):
    for d in SCRIPT_DIRS:  # sibling imports (benchmarks' _calib_common, calibration's profile_fit)
        monkeypatch.syspath_prepend(str(ROOT / d))
    missing = [m for p in SCRIPTS for m in _unresolved(p)]
    assert not missing, "scripts import names the library no longer has:\n" + "\n".join(missing)


def test_the_import_check_finds_a_missing_name(tmp_path):
    bad = tmp_path / "stale.py"
    bad.write_text("def main():\n    from particlejax.core.runner import _advance\n"
                   "from particlejax.core import no_such_module\n")
    missing = _unresolved(bad)
    assert len(missing) == 2
    assert "stale.py:2" in missing[0] and "'_advance'" in missing[0]
    assert "stale.py:3" in missing[1] and "no_such_module" in missing[1]


# Each script runs with --help in one interpreter (imports shared), as `python SCRIPT --help` would:
# its directory first on sys.path, run as __main__; argparse exits 0 after printing the usage.
_HELP_DRIVER = r"""
import contextlib, io, runpy, sys
failures = []
for path in sys.argv[1:]:
    out = io.StringIO()
    sys.argv = [path, "--help"]
    sys.path.insert(0, path.rsplit("/", 1)[0])
    code = None
    try:
        with contextlib.redirect_stdout(out):
            runpy.run_path(path, run_name="__main__")
    except SystemExit as stop:
        code = stop.code
    except BaseException as err:
        code = f"{type(err).__name__}: {err}"
    finally:
        sys.path.pop(0)
    if code not in (0, None) or "usage:" not in out.getvalue():
        failures.append(f"{path}: exit {code!r}, usage printed: {'usage:' in out.getvalue()}")
print("\n".join(failures) if failures else "ALL OK")
"""


def _has_parser(path: pathlib.Path) -> bool:
    """A script with its own argument parser, or one that runs a library ``main`` (benchmarks/tradeoff.py)."""
    text = path.read_text()
    return "parse_args(" in text or ("__main__" in text and "import main" in text)


def _helpers() -> set[pathlib.Path]:
    """The modules a sibling script imports (benchmarks/_calib_common.py), with no ``__main__`` block."""
    imported = {(p.parent, module) for p in SCRIPTS for _, module, _ in _imports(p)}
    return {p for p in SCRIPTS if (p.parent, p.stem) in imported and "__main__" not in p.read_text()}


def test_every_script_but_a_helper_has_an_argument_parser():
    # without one, `SCRIPT --help` runs the script (make_targets.py rewrote the shipped targets) and a
    # mistyped option is ignored
    helpers = _helpers()
    bare = [_rel(p) for p in SCRIPTS if not _has_parser(p) and p not in helpers]
    assert not bare, f"scripts without an argument parser: {bare}"
    assert sorted(p.name for p in helpers) == ["_calib_common.py", "profile_fit.py"]


def test_every_command_line_script_parses_help():
    scripts = [str(p) for p in SCRIPTS if _has_parser(p)]
    assert len(scripts) == len(SCRIPTS) - 2  # all but the two helpers
    env = dict(os.environ, MPLBACKEND="Agg", JAX_PLATFORMS="cpu")
    done = subprocess.run([sys.executable, "-c", _HELP_DRIVER, *scripts], capture_output=True, text=True,
                          timeout=600, env=env, cwd=ROOT)
    assert done.returncode == 0, done.stderr[-3000:]
    assert done.stdout.strip().splitlines()[-1] == "ALL OK", done.stdout[-3000:] + done.stderr[-3000:]
