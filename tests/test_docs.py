"""The documentation: tutorial scripts, their recorded output, and the strict site build.

* Each tutorial script in docs/tutorials/ runs in a subprocess, and the values it prints
  ("name: value" lines) are checked: they must be right, not merely printed.
* The recorded output shown on the tutorial pages (docs/tutorials/*.txt) must match a
  fresh run, so that the pages say what the code does today. Times are not compared.
* ``mkdocs build --strict`` must succeed: every page in the nav, no broken link, anchor or
  snippet, and an API reference that renders from the docstrings.
"""
from __future__ import annotations

import importlib.util
import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"
TUTORIALS = DOCS / "tutorials"

# Output lines whose values depend on the machine, not on the numerics.
MACHINE_DEPENDENT = re.compile(r"seconds|time|output folder", re.IGNORECASE)


def _run(script: Path, *args: str, timeout: float = 240.0) -> subprocess.CompletedProcess:
    proc = subprocess.run([sys.executable, str(script), *args], cwd=ROOT, capture_output=True,
                          text=True, timeout=timeout)
    assert proc.returncode == 0, (
        f"{script.relative_to(ROOT)} failed with exit code {proc.returncode}\n"
        f"--- stdout ---\n{proc.stdout[-3000:]}\n--- stderr ---\n{proc.stderr[-3000:]}")
    return proc


def _value(text: str):
    text = text.strip()
    if text.startswith("[") and text.endswith("]"):
        try:
            return np.array([float(t) for t in text[1:-1].split(",")])
        except ValueError:
            return text
    try:
        return float(text)
    except ValueError:
        return text


def parse_report(stdout: str) -> dict:
    """``{"name": value}`` from the script's "name: value" lines (values: float, array or str)."""
    out = {}
    for line in stdout.splitlines():
        name, sep, rest = line.partition(": ")
        if sep:
            out[name.strip()] = _value(rest)
    return out


def assert_matches_recording(fresh: dict, recording_path: Path, rtol: float = 0.05, atol: float = 1e-4):
    """The recorded output on the page must agree with a fresh run (machine-dependent lines excepted)."""
    recorded = parse_report(recording_path.read_text())
    hint = (f"{recording_path.relative_to(ROOT)} is out of date; regenerate it with "
            f"python {recording_path.with_suffix('.py').relative_to(ROOT)} > {recording_path.relative_to(ROOT)}")
    assert set(recorded) == set(fresh), f"{hint}: the printed names differ: {sorted(set(recorded) ^ set(fresh))}"
    for name, value in fresh.items():
        if MACHINE_DEPENDENT.search(name):
            continue
        old = recorded[name]
        if isinstance(value, str) or isinstance(old, str):
            assert old == value, f"{hint}: {name!r} was {old!r}, now {value!r}"
        else:
            assert np.shape(old) == np.shape(value) and np.allclose(old, value, rtol=rtol, atol=atol), \
                f"{hint}: {name!r} was {old}, now {value}"


# --------------------------------------------------------------------------- tutorials
@pytest.fixture(scope="module")
def custom_plant():
    return parse_report(_run(TUTORIALS / "custom_plant.py").stdout)


@pytest.fixture(scope="module")
def export_c(tmp_path_factory):
    out = tmp_path_factory.mktemp("export")
    return parse_report(_run(TUTORIALS / "export_c.py", "--out", str(out)).stdout), out


def test_custom_plant_model_accuracy(custom_plant):
    r = custom_plant
    assert r["one-step RMSE"] < 1e-3
    assert r["sector bound max"] < 0.02                       # |x_hat+ - x+| <= c |x| with a small c
    assert np.array_equal(r["prediction at the origin"], [0.0, 0.0])   # linear-radial kernel
    assert r["30-step error, operator recursion"] < 5e-3
    assert r["30-step error, re-lifting"] < 5e-3
    assert r["rank-60 vs exact evaluation, max rel diff"] < 1e-2


def test_custom_plant_synthesis_and_comparison(custom_plant):
    r = custom_plant
    v = r["v* (KN synthesis)"]
    assert v.shape == (2,) and -4.0 <= v[0] <= -1.0 and -3.5 <= v[1] <= -0.5
    # synthesis finds the best law of the family on the true plant
    assert r["regret of v*"] < 1e-3
    assert np.allclose(v, r["true optimum over the family"], atol=0.05)
    assert abs(r["predicted cost at v*"] / r["true cost at v*"] - 1) < 0.01
    # LQR is the linearisation's optimum, not the nonlinear plant's
    assert np.allclose(r["v (LQR)"], [-1 - np.sqrt(2), -1.9654], atol=1e-3)
    kn, lqr, nmpc = (r[f"closed-loop cost, {k}"] for k in ("KN synthesis", "LQR", "NMPC"))
    assert nmpc <= kn * 1.001 and kn < lqr          # NMPC <= KN synthesis < LQR on unseen states
    assert kn / nmpc < 1.05


def test_custom_plant_recording_is_current(custom_plant):
    assert_matches_recording(custom_plant, TUTORIALS / "custom_plant.txt")


def test_export_c_tutorial(export_c):
    r, out = export_c
    a_python = r["actions (Python)"]
    assert a_python.shape == (5,) and a_python[3] == 0.0         # u(0) = 0
    assert r["JSON round trip bit-identical"] == "True"
    assert r["max |CasADi - Python|"] < 1e-15
    assert r["CasADi file reloads"] == "True"
    assert np.all(r["closed-loop eigenvalues at 0"] < 1.0)      # the law stabilises the origin
    assert r["max |do-mpc - plant.simulate|"] < 1e-6
    assert np.all(np.abs(r["do-mpc loop final state"]) < 1e-3)
    for f in ("kn_cstr_3param.json", "kn_cstr_3param.casadi", "c/kn_cstr_3param.c", "c/kn_cstr_3param.h",
              "c/main.c"):
        assert (out / f).is_file(), f
    if "actions (C)" not in r:
        pytest.skip("no C compiler (cc) on this machine: the C part of the tutorial was skipped")
    assert (out / "c" / "controller_demo").is_file()
    np.testing.assert_allclose(r["actions (C)"], a_python, rtol=0, atol=1e-10)   # printed to 10 digits
    assert r["max |C - Python|"] < 1e-15
    assert 0 < r["C time per call (ns)"] < 1e4


def test_export_c_recording_is_current(export_c):
    assert_matches_recording(export_c[0], TUTORIALS / "export_c.txt")


@pytest.fixture(scope="module")
def benchmark_your_plant(tmp_path_factory):
    out = tmp_path_factory.mktemp("platform")
    return parse_report(_run(TUTORIALS / "benchmark_your_plant.py", "--out", str(out)).stdout), out


def test_benchmark_your_plant_tutorial(benchmark_your_plant):
    r, out = benchmark_your_plant
    assert r["rows"] == 15 and r["failed rows"] == 0 and r["skipped rows"] == 0
    assert r["cost, lqr_discrete"] == pytest.approx(r["hand-simulated cost, lqr_discrete"], rel=1e-5)
    for k in ("lqr", "lqr_discrete", "kn_synthesis_gain", "sindy_tuned", "direct_tpe", "direct_cma"):
        assert r[f"regret, {k}"] > -1e-6, k          # no law of the family beats its optimum
    assert r["regret, kn_synthesis_gain"] < 0.05
    for k in ("nmpc_casadi", "nmpc_do_mpc", "linear_mpc_osqp"):
        assert abs(r[f"regret, {k}"]) < 5e-3, k
    assert r["data, direct_cma"].endswith("rollouts of 30 steps")
    for f in ("table.md", "table.csv", "results.json", "orbits.png"):
        assert (out / f).is_file(), f


def test_benchmark_your_plant_recording_is_current(benchmark_your_plant):
    assert_matches_recording(benchmark_your_plant[0], TUTORIALS / "benchmark_your_plant.txt")


# --------------------------------------------------------------------------- the site
def _nav_files(nav) -> list[str]:
    files = []
    for item in nav:
        if isinstance(item, str):
            files.append(item)
        elif isinstance(item, dict):
            for value in item.values():
                files.extend(_nav_files(value) if isinstance(value, list) else [value])
    return files


def test_nav_lists_every_page():
    yaml = pytest.importorskip("yaml", reason="PyYAML (a dependency of mkdocs) is not installed")
    config = yaml.safe_load((ROOT / "mkdocs.yml").read_text())
    nav = [f for f in _nav_files(config["nav"]) if not f.startswith(("http://", "https://"))]
    assert len(nav) == len(set(nav)), "a page is listed twice in the nav"
    missing = [f for f in nav if not (DOCS / f).is_file()]
    assert not missing, f"nav entries without a file: {missing}"
    not_in_nav = {line.strip().lstrip("/") for line in config.get("not_in_nav", "").splitlines() if line.strip()}
    pages = {p.relative_to(DOCS).as_posix() for p in DOCS.rglob("*.md")}
    assert pages - not_in_nav == set(nav), f"pages missing from the nav: {sorted(pages - not_in_nav - set(nav))}"


def test_mkdocs_build_strict(tmp_path):
    missing = [m for m in ("mkdocs", "material", "mkdocstrings", "mkdocstrings_handlers.python")
               if importlib.util.find_spec(m.split(".")[0]) is None]
    if missing:
        pytest.skip(f"the docs toolchain is not installed ({', '.join(missing)}); "
                    'pip install -e ".[docs]" to run the strict build')
    site = tmp_path / "site"
    env = {**os.environ, "NO_MKDOCS_2_WARNING": "1"}     # silence Material's end-of-life banner
    proc = subprocess.run([sys.executable, "-m", "mkdocs", "build", "--strict", "--site-dir", str(site)],
                          cwd=ROOT, capture_output=True, text=True, timeout=300, env=env)
    assert proc.returncode == 0, f"mkdocs build --strict failed:\n{proc.stderr[-6000:]}"
    # the tutorial pages include the scripts and their recorded output (snippets)
    page = (site / "tutorials" / "custom-plant" / "index.html").read_text()
    assert "sample_snapshots" in page and "one-step RMSE" in page
    assert "kn_cstr_3param_eval" in (site / "tutorials" / "export-c" / "index.html").read_text()
    # the API reference is rendered from the docstrings
    api = (site / "api" / "operators" / "index.html").read_text()
    assert "Kernel-EDMD estimate of the Koopman" in api
    # the comparison page embeds the generated table
    assert "compare cstr" in (site / "studies" / "compare" / "index.html").read_text()
