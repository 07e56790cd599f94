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
    """``lint-imports`` (import-linter) keeps every contract of pyproject.toml: the layer order, no
    import of ``comparisons`` or ``models`` from the library except the CLI's lazy ones, the rooms of
    ``comparisons/`` in their order, and no import circle inside ``comparisons/``."""
    exe = shutil.which("lint-imports")
    assert exe is not None, "import-linter is part of the test extra: pip install -e '.[test]'"
    run = subprocess.run([exe, "--config", str(ROOT / "pyproject.toml")], cwd=ROOT, capture_output=True,
                         text=True, timeout=300)
    assert run.returncode == 0, run.stdout[-4000:] + run.stderr[-2000:]
    assert "0 broken" in run.stdout and "5 kept" in run.stdout, run.stdout[-2000:]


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


@pytest.mark.parametrize("planted, broken", [
    ("comparisons/engine/outputs.py", "- .outputs -> .api"),
    ("comparisons/peers/_common.py", "comparisons.peers._common -> comparisons.engine.api"),
])
def test_comparisons_contracts_would_catch_a_circle_or_an_upward_import(tmp_path, planted, broken):
    """The ``comparisons/`` contracts are not vacuous: a function-level import of the engine's ``api`` from
    ``outputs`` (the circle that was) or from the peers (upwards) fails ``lint-imports``."""
    exe = shutil.which("lint-imports")
    assert exe is not None
    for pkg in PACKAGES:
        shutil.copytree(ROOT / pkg, tmp_path / pkg, ignore=shutil.ignore_patterns("__pycache__"))
    shutil.copy(ROOT / "pyproject.toml", tmp_path / "pyproject.toml")
    target = tmp_path / planted
    target.write_text(target.read_text() + "\n\ndef _planted():\n    from comparisons.engine.api import compare\n"
                      "    return compare\n")
    run = subprocess.run([exe, "--config", str(tmp_path / "pyproject.toml"), "--no-cache"], cwd=tmp_path,
                         capture_output=True, text=True, timeout=300,
                         env={"PYTHONPATH": str(tmp_path), "PATH": str(Path(exe).parent)})
    assert run.returncode != 0
    assert broken in run.stdout, run.stdout[-3000:]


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
    """``import kncontrol`` prints nothing and loads no layer; attribute access loads one on demand, and the
    deprecated alias ``kncontrol.baselines`` gives the same object with one FutureWarning naming the new name."""
    code = ("import sys, warnings, kncontrol; heavy = sorted(m for m in sys.modules if m.startswith('kncontrol.'));"
            "import json; print(json.dumps(heavy)); kncontrol.control.NonlinearMPC; kncontrol.control.LinearMPC\n"
            "with warnings.catch_warnings(record=True) as caught:\n"
            "    warnings.simplefilter('always'); same = kncontrol.baselines.lqr is kncontrol.control.lqr\n"
            "print(json.dumps([same, 'kncontrol.control.nmpc' in sys.modules,"
            " [(w.category.__name__, str(w.message)) for w in caught]]))")
    run = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert run.returncode == 0, run.stderr
    first, second = run.stdout.splitlines()
    assert json.loads(first) == []
    assert json.loads(second) == [True, True, [["FutureWarning", "kncontrol.baselines.lqr is a deprecated alias "
                                                 "of kncontrol.control.lqr; use kncontrol.control.lqr"]]]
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


# ------------------------------------------------------------------ the learning layer's insides
def _module_imports(path: Path, modules: set) -> set:
    """The repository modules ``path`` imports, at module level or inside functions."""
    own = _module_name(path)
    package = own if path.name == "__init__.py" else own.rpartition(".")[0]

    def resolve(name):
        while name and name not in modules:
            name = name.rpartition(".")[0]
        return name or None

    found = set()
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.Import):
            found.update(resolve(a.name) for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                source = ".".join(base[: len(base) - (node.level - 1)] + ([node.module] if node.module else []))
            else:
                source = node.module or ""
            found.update(f"{source}.{a.name}" if f"{source}.{a.name}" in modules else resolve(source)
                         for a in node.names)
    return found - {None, own}


def _import_cycles(graph: dict) -> list:
    """The strongly connected components of more than one module (Tarjan), each sorted."""
    index, low, stack, on, out = {}, {}, [], set(), []

    def visit(v):
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in sorted(graph.get(v, ())):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while not comp or comp[-1] != v:
                comp.append(stack.pop())
                on.discard(comp[-1])
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return sorted(out)


def test_no_import_circle_in_the_library():
    """No two library modules import each other, directly or through others, function-level imports
    included (they were ``learning/input_state.py`` <-> ``learning/surrogate.py`` and
    ``policies/family.py`` <-> ``policies/explicit.py``)."""
    paths = list(_sources("kncontrol"))
    modules = {_module_name(p) for p in paths}
    graph = {_module_name(p): _module_imports(p, modules) for p in paths}
    assert graph["kncontrol.learning.surrogate"] and graph["kncontrol.policies.family"]   # the scan sees imports
    assert _import_cycles(graph) == []


def test_no_import_circle_in_the_experiments_layer():
    """The same check over ``comparisons/`` (the engine's circles were ``api`` <-> ``outputs`` and
    ``benchmark`` <-> ``registry`` <-> ``cstr``; import-linter's ``acyclic_siblings`` contract keeps it too)."""
    paths = list(_sources("comparisons"))
    modules = {_module_name(p) for p in paths}
    graph = {_module_name(p): _module_imports(p, modules) for p in paths}
    assert "comparisons.engine.outputs" in graph["comparisons.engine.sweep"]       # the scan sees imports
    assert _import_cycles(graph) == []


def test_import_circle_check_sees_function_level_imports(tmp_path):
    """The check is not vacuous: a function-level import back to an importer is a circle."""
    target = ROOT / "kncontrol" / "_planted_cycle.py"
    try:
        target.write_text("def f():\n    from kncontrol.learning import input_state\n")
        modules = {_module_name(p) for p in _sources("kncontrol")}
        found = _module_imports(target, modules)
    finally:
        target.unlink(missing_ok=True)
    assert found == {"kncontrol.learning.input_state"}
    graph = {"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}
    assert _import_cycles(graph) == [["a", "b", "c"]]


def test_estimators_are_composed_not_chained():
    """The estimators' MRO has at most 4 classes (``object`` not counted): the solvers are fit objects
    the estimator holds, not mixins."""
    from kncontrol import InputStateKoopman, KoopmanNemytskii

    for cls in (KoopmanNemytskii, InputStateKoopman):
        chain = [c.__name__ for c in cls.__mro__ if c is not object]
        assert len(chain) <= 4, chain


def _getattr_defaults_on_self(path: Path) -> list:
    bad = []
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.Call) and isinstance(node.func, ast.Name) and node.func.id == "getattr" \
                and len(node.args) == 3 and isinstance(node.args[0], ast.Name) and node.args[0].id == "self":
            bad.append(f"{path.relative_to(ROOT)}:{node.lineno}")
    return bad


def test_no_getattr_with_a_default_on_self_in_learning():
    """Fitted state is there or the model is not fitted: no ``getattr(self, "...", default)`` in learning."""
    bad = [b for p in _sources("kncontrol/learning") for b in _getattr_defaults_on_self(p)]
    assert bad == [], bad
    probe = ROOT / "tests" / "_tmp_getattr.py"
    try:
        probe.write_text("class A:\n    def f(self):\n        return getattr(self, 'x_', None)\n")
        assert _getattr_defaults_on_self(probe) == ["tests/_tmp_getattr.py:3"]
    finally:
        probe.unlink(missing_ok=True)


SOLVER_NAMES = {"dense", "nystrom", "sparse"}
# solver branches outside kncontrol/learning/solvers/ that remain, with the reason
ALLOWED_SOLVER_BRANCHES = {
}


def _solver_branches(path: Path) -> list:
    """``_is_sparse`` / ``_is_nystrom``, and comparisons of a ``solver``/``solver_`` against a solver name."""
    def named_solver(node):
        name = node.attr if isinstance(node, ast.Attribute) else node.id if isinstance(node, ast.Name) else None
        if isinstance(node, ast.Call) and isinstance(node.func, ast.Name) and node.func.id == "getattr":
            arg = node.args[1] if len(node.args) > 1 else None
            name = arg.value if isinstance(arg, ast.Constant) else None
        return name in ("solver", "solver_")

    bad = []
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, (ast.Attribute, ast.Name)) and (node.attr if isinstance(node, ast.Attribute)
                                                            else node.id) in ("_is_sparse", "_is_nystrom"):
            bad.append(f"{path.relative_to(ROOT)}:{node.lineno}")
        elif isinstance(node, ast.Compare):
            sides = [node.left, *node.comparators]
            if any(named_solver(s) for s in sides) and any(isinstance(s, ast.Constant) and s.value in SOLVER_NAMES
                                                            for s in sides):
                bad.append(f"{path.relative_to(ROOT)}:{node.lineno}")
    return bad


def test_no_solver_branch_outside_the_solvers_package():
    """Which solver a model was fitted with is asked in one place, ``kncontrol/learning/solvers/``: the
    fit object answers for itself everywhere else."""
    solvers = ROOT / "kncontrol" / "learning" / "solvers"
    bad = [b for p in _sources("kncontrol") if solvers not in p.parents
           and str(p.relative_to(ROOT)) not in ALLOWED_SOLVER_BRANCHES for b in _solver_branches(p)]
    assert bad == [], bad
    for name in ALLOWED_SOLVER_BRANCHES:           # an exemption with nothing to exempt is stale
        assert _solver_branches(ROOT / name), name
    probe = ROOT / "tests" / "_tmp_branch.py"
    try:
        probe.write_text("def f(m):\n    if m._is_sparse:\n        pass\n    return m.solver_ == 'nystrom'\n")
        assert _solver_branches(probe) == ["tests/_tmp_branch.py:2", "tests/_tmp_branch.py:4"]
    finally:
        probe.unlink(missing_ok=True)


def test_fit_is_short_and_sets_no_scratch_attribute():
    """``KernelEDMD._fit`` is under 50 lines (docstring excluded), and it and the steps it calls assign
    only public fitted attributes (``name_``), never private scratch (``self._x = ...``)."""
    from kncontrol.learning import edmd

    tree = ast.parse(Path(edmd.__file__).read_text())
    cls = next(n for n in tree.body if isinstance(n, ast.ClassDef) and n.name == "KernelEDMD")
    methods = {n.name: n for n in cls.body if isinstance(n, ast.FunctionDef)}
    fit = methods["_fit"]
    body = fit.body[1:] if isinstance(fit.body[0], ast.Expr) else fit.body
    assert body[-1].end_lineno - body[0].lineno + 1 < 50
    for name in ("_fit", "_usable_data", "_problem", "_record"):
        for node in ast.walk(methods[name]):
            if isinstance(node, ast.Attribute) and isinstance(node.ctx, ast.Store) \
                    and isinstance(node.value, ast.Name) and node.value.id == "self":
                assert node.attr.endswith("_") and not node.attr.startswith("_"), (name, node.attr)


def test_a_refit_replaces_the_fit_object_whole():
    """Dense, then Nyström, then sparse, then dense again on one estimator: each fit leaves only its own
    solver's state (nothing of the previous solver is deleted by name, nor left behind)."""
    import numpy as np

    from kncontrol import KoopmanNemytskii, sample_snapshots
    from kncontrol.learning import solvers
    from models import tank

    p, f = tank.plant(), tank.policy_family()
    data = sample_snapshots(p, f, 120, method="sobol", seed=0)
    model = KoopmanNemytskii(scales="sparsity", regularization=1e-8)
    seen = []
    for solver, kind in (("dense", solvers.DenseEstimate), ("nystrom", solvers.NystromEstimate),
                         ("sparse", solvers.SparseEstimate), ("dense", solvers.DenseEstimate)):
        model.set_params(solver=solver, n_centers=60, n_neighbors=24).fit(data, family=f)
        assert type(model.estimate_) is kind and model.solver_ == solver
        assert all(e is not model.estimate_ for e in seen)
        seen.append(model.estimate_)
        assert hasattr(model, "Theta_") == (solver == "dense") and hasattr(model, "P_") == (solver != "sparse")
        assert hasattr(model, "nystrom_") == (solver == "nystrom") and hasattr(model, "sparse_") == (solver == "sparse")
        private = sorted(k for k in vars(model) if k.startswith("_"))
        assert private == [], private
        # the one-step prediction is the fit object's: C (k_X ∘ k_V) over its rows
        x, v = np.array([[0.7]]), np.array([[0.1]])
        np.testing.assert_array_equal(model.predict(x, v), model.estimate_.features(x, v) @ model.C_.T)
    with pytest.raises(AttributeError, match="read-only"):
        model.C_ = model.C_


def _learning_classes_named(path: Path) -> list:
    """Classes of ``kncontrol.learning`` that a module imports (at any level) or names as ``learning.X``."""
    import importlib
    import inspect

    tree = ast.parse(path.read_text())
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and (node.module or "").startswith("kncontrol.learning"):
            mod = importlib.import_module(node.module)
            out += [f"{path.relative_to(ROOT)}:{node.lineno}:{a.name}" for a in node.names
                    if inspect.isclass(getattr(mod, a.name, None))]
    return out


def test_synthesis_names_no_learning_class():
    """The synthesis layer asks a model what it can do (``kncontrol.protocols.CostModel``) instead of
    testing its class: it imports no class from ``kncontrol.learning``."""
    bad = [b for p in _sources("kncontrol/synthesis") for b in _learning_classes_named(p)]
    assert bad == [], bad
    probe = ROOT / "tests" / "_tmp_synthesis_probe.py"
    try:
        probe.write_text("def f(m):\n    from kncontrol.learning.policy_evaluation import PolicyEvaluation\n"
                         "    from kncontrol.learning import default_estimator\n    return isinstance(m, PolicyEvaluation)\n")
        assert _learning_classes_named(probe) == ["tests/_tmp_synthesis_probe.py:2:PolicyEvaluation"]
    finally:
        probe.unlink(missing_ok=True)


#: Functions allowed a body over MAX_FUNCTION_LINES (docstring excluded), with the reason (none: keep it so).
LONG_FUNCTIONS: dict[str, str] = {}
MAX_FUNCTION_LINES = 80


def _long_functions(path: Path, limit: int) -> dict:
    """``{"path:name": body lines}`` of the functions in ``path`` whose body (docstring excluded) exceeds ``limit``."""
    out = {}
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
            body = node.body
            first = body[0]
            if isinstance(first, ast.Expr) and isinstance(first.value, ast.Constant) and isinstance(first.value.value, str):
                if len(body) == 1:
                    continue
                first = body[1]
            n = node.end_lineno - first.lineno + 1
            if n > limit:
                out[f"{path.relative_to(ROOT)}:{node.name}"] = n
    return out


def test_function_bodies_are_at_most_80_lines():
    found = {k: v for p in _sources("kncontrol") for k, v in _long_functions(p, MAX_FUNCTION_LINES).items()}
    assert set(found) - set(LONG_FUNCTIONS) == set(), {k: found[k] for k in set(found) - set(LONG_FUNCTIONS)}
    assert set(LONG_FUNCTIONS) - set(found) == set(), "stale exemptions: " + str(set(LONG_FUNCTIONS) - set(found))
    probe = ROOT / "tests" / "_tmp_long.py"
    try:
        probe.write_text('def f():\n    """Doc."""\n' + "    x = 1\n" * 3 + "\n\ndef g():\n    pass\n")
        assert _long_functions(probe, 2) == {"tests/_tmp_long.py:f": 3}
    finally:
        probe.unlink(missing_ok=True)
