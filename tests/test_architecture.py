"""The architecture, enforced: layer contracts, no private names across modules, module sizes, no duplication.

The layers and what each may import are declared in ``pyproject.toml`` (``[tool.importlinter]``) and
explained in ``docs/architecture.md``.
"""
from __future__ import annotations

import ast
import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("kncontrol", "comparisons", "models")
# modules allowed above ~400 lines of code (docstrings, comments and blank lines excluded), with the reason
LARGE_MODULES: dict[str, str] = {}
MAX_CODE_LINES = 400


def _sources(*packages):
    for pkg in packages:
        yield from sorted((ROOT / pkg).rglob("*.py"))


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def _is_module(dotted: str) -> bool:
    """Whether ``dotted`` names a module or package of this repository."""
    p = ROOT.joinpath(*dotted.split("."))
    return p.with_suffix(".py").exists() or (p / "__init__.py").exists()


def test_import_linter_layer_contracts_hold():
    """``lint-imports`` (import-linter) keeps every contract of pyproject.toml: the layer order, and no
    import of ``comparisons`` or ``models`` from the library except the CLI's lazy ones."""
    exe = shutil.which("lint-imports")
    assert exe is not None, "import-linter is part of the test extra: pip install -e '.[test]'"
    run = subprocess.run([exe, "--config", str(ROOT / "pyproject.toml")], cwd=ROOT, capture_output=True,
                         text=True, timeout=300)
    assert run.returncode == 0, run.stdout[-4000:] + run.stderr[-2000:]
    assert "0 broken" in run.stdout and "3 kept" in run.stdout, run.stdout[-2000:]


def test_import_linter_would_catch_an_upward_import(tmp_path):
    """The contract is not vacuous: a copy of the tree in which the bottom layer imports the top one fails."""
    exe = shutil.which("lint-imports")
    assert exe is not None
    for pkg in PACKAGES:
        shutil.copytree(ROOT / pkg, tmp_path / pkg, ignore=shutil.ignore_patterns("__pycache__"))
    shutil.copy(ROOT / "pyproject.toml", tmp_path / "pyproject.toml")
    plant = tmp_path / "kncontrol" / "systems" / "plant.py"
    plant.write_text(plant.read_text() + "\nfrom kncontrol.control import lqr  # noqa: E402\n")
    run = subprocess.run([exe, "--config", str(tmp_path / "pyproject.toml"), "--no-cache"], cwd=tmp_path,
                         capture_output=True, text=True, timeout=300,
                         env={"PYTHONPATH": str(tmp_path), "PATH": str(Path(exe).parent)})
    assert run.returncode != 0
    assert "kncontrol.systems.plant -> kncontrol.control" in run.stdout, run.stdout[-3000:]


def _private_imports(path: Path) -> list[str]:
    """``from M import _name`` where ``_name`` is not a module: a private name used outside its module."""
    tree = ast.parse(path.read_text(), filename=str(path))
    own = _module_name(path)
    package = own if path.name == "__init__.py" else own.rpartition(".")[0]
    bad = []
    for node in ast.walk(tree):
        if not isinstance(node, ast.ImportFrom):
            continue
        if node.level:
            base = package.split(".")
            base = base[: len(base) - (node.level - 1)]
            source = ".".join(base + ([node.module] if node.module else []))
        else:
            source = node.module or ""
        if source.split(".")[0] not in PACKAGES:
            continue
        for alias in node.names:
            name = alias.name
            if name.startswith("_") and not name.startswith("__") and not _is_module(f"{source}.{name}"):
                bad.append(f"{path.relative_to(ROOT)}:{node.lineno}: from {source} import {name}")
    return bad


def test_no_module_imports_a_private_name_of_another():
    """Shared helpers have public names in private modules (``kncontrol._validation.as_batch``); nothing in
    the library, the experiments or the models reaches into another module's ``_private`` names."""
    bad = [b for path in _sources(*PACKAGES) for b in _private_imports(path)]
    assert bad == [], "\n".join(bad)


def test_private_import_check_catches_one(tmp_path):
    """The AST check itself finds a planted private import (and ignores private *modules*)."""
    target = ROOT / "kncontrol" / "_planted_check.py"
    try:
        target.write_text("from kncontrol.learning.edmd import _check_spread\nfrom kncontrol import _validation\n")
        found = _private_imports(target)
    finally:
        target.unlink(missing_ok=True)
    assert found == ["kncontrol/_planted_check.py:1: from kncontrol.learning.edmd import _check_spread"]


def code_lines(path: Path) -> int:
    """Lines of code: not blank, not a comment, not inside a docstring."""
    src = path.read_text()
    tree = ast.parse(src)
    doc = set()
    for node in ast.walk(tree):
        if isinstance(node, (ast.Module, ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef)) and node.body:
            first = node.body[0]
            if isinstance(first, ast.Expr) and isinstance(first.value, ast.Constant) \
                    and isinstance(first.value.value, str):
                doc.update(range(first.lineno, first.end_lineno + 1))
    return sum(1 for i, line in enumerate(src.splitlines(), 1)
               if line.strip() and not line.strip().startswith("#") and i not in doc)


def test_code_lines_counts_what_it_says():
    src = '"""Doc\n\nmore."""\n# comment\n\nx = 1\n\n\ndef f():\n    """One."""\n    return x\n'
    p = ROOT / "tests" / "_tmp_code_lines.py"
    try:
        p.write_text(src)
        assert code_lines(p) == 3                     # x = 1, def f():, return x
    finally:
        p.unlink(missing_ok=True)


def test_no_library_module_is_over_about_400_lines_of_code():
    sizes = {str(p.relative_to(ROOT)): code_lines(p) for p in _sources("kncontrol", "comparisons")}
    over = {k: v for k, v in sizes.items() if v > MAX_CODE_LINES and k not in LARGE_MODULES}
    assert over == {}, f"modules over {MAX_CODE_LINES} lines of code: {over}"


def test_import_kncontrol_is_quiet_and_lazy():
    """``import kncontrol`` prints nothing and loads no layer; attribute access loads one on demand."""
    code = ("import sys, kncontrol; heavy = sorted(m for m in sys.modules if m.startswith('kncontrol.'));"
            "import json; print(json.dumps(heavy));"
            "kncontrol.baselines.NonlinearMPC; kncontrol.control.LinearMPC;"
            "print(json.dumps([kncontrol.baselines.lqr is kncontrol.control.lqr,"
            " 'kncontrol.control.nmpc' in sys.modules]))")
    run = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert run.returncode == 0, run.stderr
    first, second = run.stdout.splitlines()
    assert json.loads(first) == []
    assert json.loads(second) == [True, True]
    assert run.stderr == ""


def test_every_layer_resolves_as_an_attribute():
    import kncontrol

    for name in kncontrol.SUBMODULES:
        mod = getattr(kncontrol, name)
        assert mod.__name__ == f"kncontrol.{name}"
    with pytest.raises(AttributeError, match="has no attribute 'nonexistent'"):
        kncontrol.nonexistent                                      # noqa: B018


# Duplicated blocks pylint may report, with the reason each is kept (none today).
ALLOWED_DUPLICATES: dict[frozenset, str] = {}


def test_no_duplicated_block_of_four_lines_in_the_library():
    """pylint's duplicate-code check (``--min-similarity-lines=4``; docstrings, comments, imports and
    signatures ignored) finds no block repeated across library modules: one home each for the jittered
    Cholesky (``_linalg``), atomic writes (``_io``), solver options (``control/solver_options``), ..."""
    pytest.importorskip("pylint", reason="pylint is part of the test extra")
    run = subprocess.run([sys.executable, "-m", "pylint", "--disable=all", "--enable=duplicate-code",
                          "--min-similarity-lines=4", "--ignore-imports=yes", "--ignore-signatures=yes",
                          "--ignore-docstrings=yes", "--ignore-comments=yes", "--score=no", "kncontrol"],
                         cwd=ROOT, capture_output=True, text=True, timeout=600)
    blocks, current = [], []
    for line in run.stdout.splitlines():
        if "R0801" in line:
            if current:
                blocks.append(current)
            current = []
        elif line.startswith("=="):
            current.append(line[2:].split(":")[0])
    if current:
        blocks.append(current)
    found = [b for b in blocks if frozenset(b) not in ALLOWED_DUPLICATES]
    assert found == [], run.stdout[-6000:]
    assert run.returncode in (0, 8), run.stderr[-2000:]     # 8: refactor messages only (R0801)
