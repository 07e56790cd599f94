"""Mutation run over the numerical core: kernels, the EDMD core, the KN operator, kernel SoS, synthesis.

Run as a script, not in CI (docs/mutation.md has the figures and the list of equivalent survivors)::

    python -m venv --system-site-packages /tmp/mut/venv
    /tmp/mut/venv/bin/pip install cosmic-ray==8.9.0
    /tmp/mut/venv/bin/python tools/mutation_run.py --sample 20 --seed 0 --json /tmp/mut/run.json

Mutants come from cosmic-ray's core operators (its parso-based mutation generator,
``cosmic_ray.mutating.mutate_code``); this script only chooses, applies and tests them, so
that a seeded sample per module can be drawn and each module runs its own test command.

How one run goes:

1. The working tree (tracked and untracked, not ignored files, as ``git ls-files`` lists them)
   is copied to a fresh directory under ``--workdir``; nothing is written to the source tree.
2. For each module the unmutated copy's test command runs once (it must pass); its wall time
   sets the timeout (``--timeout`` seconds, or by default ``max(60, 3 x baseline + 30)``).
3. The pool is every mutant of cosmic-ray's core operators in the module, less those that can
   only be equivalent or stillborn by construction: mutations inside annotations (every module
   has ``from __future__ import annotations``, so they are never evaluated); arithmetic <->
   bitwise operator swaps (``a * b`` -> ``a >> b`` on floats raises at once, ``mask & m`` ->
   ``mask * m`` on booleans is the same); and mutants whose code equals another's.
4. ``--sample N`` mutants per module are drawn without replacement with
   ``random.Random(f"{seed}:{module}")``; ``--sample 0`` takes the whole pool.
5. Each mutant is written into the copy, the module's test command runs in a new process
   group with ``OMP_NUM_THREADS=1`` and ``PYTHONPATH`` at the copy, and the original source is
   written back. Exit status 0 is *survived*, any other *killed*, over the timeout *timeout*.
6. Per-module survival rates (survived / tested, with a 95 % Wilson interval) are printed;
   ``--json`` writes every mutant: module, line, operator, diff, outcome, the killing test.

``--rerun OLD.json`` re-tests the survivors of an earlier run (found again in the current
source by their operator and diff, since the files may have been edited in between).
"""
from __future__ import annotations

import argparse
import difflib
import json
import math
import os
import random
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PYTEST_FLAGS = ["-x", "-q", "-p", "no:cacheprovider"]
KILLS_FILE = "tests/test_mutation_kills.py"

# module key -> (source path, test files that exercise it); the module's own doctests are added.
MODULES: dict[str, tuple[str, tuple[str, ...]]] = {
    "wendland": ("kncontrol/kernels/wendland.py", ("tests/test_kernels.py", "tests/test_scales.py")),
    "kernels": ("kncontrol/kernels/radial.py", ("tests/test_kernels.py", "tests/test_scales.py")),
    "edmd": (
        "kncontrol/learning/edmd.py",
        ("tests/test_koopman_nemytskii.py", "tests/test_trust.py", "tests/test_input_state.py"),
    ),
    "operators": (
        "kncontrol/learning/koopman_nemytskii.py",
        ("tests/test_koopman_nemytskii.py", "tests/test_trust.py", "tests/test_input_state.py"),
    ),
    "policy_evaluation": (
        "kncontrol/learning/policy_evaluation.py",
        ("tests/test_koopman_nemytskii.py", "tests/test_trust.py"),
    ),
    "kernel_sos": ("kncontrol/optimize/kernel_sos.py", ("tests/test_kernel_sos.py",)),
    "sos_dual": ("kncontrol/optimize/dual.py", ("tests/test_kernel_sos.py",)),
    "synthesis": ("kncontrol/synthesis/synthesizer.py", ("tests/test_synthesis_export.py", "tests/test_trust.py")),
}

_ARITH = {"Add", "Sub", "Mul", "Div", "FloorDiv", "Mod", "Pow"}
_BITWISE = {"RShift", "LShift", "BitOr", "BitAnd", "BitXor"}


@dataclass
class Mutant:
    module: str
    path: str
    operator: str
    occurrence: int
    line: int
    col: int
    diff: str = ""
    removed: list[str] = field(default_factory=list)
    added: list[str] = field(default_factory=list)
    outcome: str = "pending"  # killed | survived | timeout | error | gone
    seconds: float = 0.0
    killed_by: str = ""


def _require_cosmic_ray():
    import importlib.util

    if importlib.util.find_spec("cosmic_ray") is None:  # pragma: no cover - depends on the environment
        raise SystemExit(
            "tools/mutation_run.py needs cosmic-ray (pip install cosmic-ray==8.9.0, best in a venv "
            "made with --system-site-packages); it is not installed for " + sys.executable
        )


def _operators():
    """(name, instance) of cosmic-ray's core operators that take no arguments, minus the swaps we drop."""
    import cosmic_ray.plugins

    out = []
    for name in cosmic_ray.plugins.operator_names():
        cls = cosmic_ray.plugins.get_operator(name)
        if cls.arguments():
            continue  # variable replacer/inserter: need a named variable and draw unseeded numbers
        m = re.match(r"core/ReplaceBinaryOperator_(\w+?)_(\w+)$", name)
        if m:
            a, b = m.groups()
            if (a in _ARITH and b in _BITWISE) or (a in _BITWISE and b in _ARITH):
                continue
        out.append((name, cls()))
    return out


def _annotation_spans(tree):
    """(start, end) positions of every annotation in a parso tree."""
    from cosmic_ray.ast import ast_nodes

    spans = []
    for node in ast_nodes(tree):
        ann = None
        if node.type == "param" or node.type == "funcdef":
            ann = getattr(node, "annotation", None)
        elif node.type == "annassign":
            ann = node.children[1]
        if ann is not None:
            spans.append((ann.start_pos, ann.end_pos))
    return spans


def _inside(pos, spans) -> bool:
    return any(s <= pos < e for s, e in spans)


def _diff(original: str, mutated: str, path: str):
    lines = list(
        difflib.unified_diff(
            original.split("\n"), mutated.split("\n"), fromfile=f"a/{path}", tofile=f"b/{path}", lineterm="", n=1
        )
    )
    removed = [ln[1:] for ln in lines[2:] if ln.startswith("-")]
    added = [ln[1:] for ln in lines[2:] if ln.startswith("+")]
    return "\n".join(lines), removed, added


def enumerate_pool(module: str, source: str) -> list[Mutant]:
    """Every retained mutant of ``module`` (its code is made lazily by :func:`materialise`)."""
    from cosmic_ray.ast import ast_nodes, get_ast

    path = MODULES[module][0]
    tree = get_ast(source)
    spans = _annotation_spans(tree)
    pool = []
    for name, op in _operators():
        occurrence = 0
        for node in ast_nodes(tree):
            for start, _end in op.mutation_positions(node):
                if not _inside(start, spans):
                    pool.append(Mutant(module, path, name, occurrence, start[0], start[1]))
                occurrence += 1
    return pool


_CODE: dict[tuple[str, int, int], str | None] = {}  # (operator, occurrence, hash(source)) -> mutated source


def materialise(m: Mutant, source: str) -> str | None:
    """The mutated source of ``m`` (fills its diff), or None if cosmic-ray makes no change."""
    import cosmic_ray.plugins
    from cosmic_ray.mutating import mutate_code

    key = (m.operator, m.occurrence, hash(source))
    if key not in _CODE:
        code = mutate_code(source, cosmic_ray.plugins.get_operator(m.operator)(), m.occurrence)
        _CODE[key] = None if code is None or code == source else code
    code = _CODE[key]
    if code is not None and not m.diff:
        m.diff, m.removed, m.added = _diff(source, code, m.path)
    return code


def copy_tree(dest: Path) -> None:
    """Copy the working tree's tracked and untracked (not ignored) files to ``dest``."""
    files = subprocess.run(
        ["git", "-C", str(ROOT), "ls-files", "-z", "--cached", "--others", "--exclude-standard"],
        check=True,
        capture_output=True,
    ).stdout.split(b"\0")
    for raw in files:
        if not raw:
            continue
        rel = raw.decode()
        src = ROOT / rel
        if not src.is_file():
            continue  # deleted in the working tree
        target = dest / rel
        target.parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(src, target)


def command_for(module: str, copy: Path, with_kills: bool) -> list[str]:
    path, tests = MODULES[module]
    files = [path, *tests]  # doctests first: fast and specific to the module
    if with_kills and (copy / KILLS_FILE).is_file():
        files.append(KILLS_FILE)
    return [sys.executable, "-m", "pytest", *PYTEST_FLAGS, *files]


def _env(copy: Path) -> dict[str, str]:
    env = dict(os.environ)
    env.update(
        OMP_NUM_THREADS="1",
        OPENBLAS_NUM_THREADS="1",
        MKL_NUM_THREADS="1",
        PYTHONPATH=str(copy),
        PYTHONDONTWRITEBYTECODE="1",
        KNCONTROL_NO_PROGRESS="1",
    )
    return env


def run_tests(cmd: list[str], copy: Path, timeout: float) -> tuple[str, float, str]:
    """(outcome, seconds, first failing test) of one run of ``cmd`` in ``copy``."""
    t0 = time.perf_counter()
    proc = subprocess.Popen(
        cmd, cwd=copy, env=_env(copy), stdout=subprocess.PIPE, stderr=subprocess.STDOUT, start_new_session=True
    )
    try:
        out, _ = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        try:
            os.killpg(proc.pid, signal.SIGKILL)
        except OSError:
            proc.kill()
        proc.communicate()
        return "timeout", time.perf_counter() - t0, ""
    seconds = time.perf_counter() - t0
    text = out.decode(errors="replace")
    if proc.returncode == 0:
        return "survived", seconds, ""
    hit = re.search(r"^(?:FAILED|ERROR) (\S+)", text, re.M)
    why = hit.group(1) if hit else f"exit {proc.returncode}: " + " | ".join(text.strip().splitlines()[-2:])
    return "killed", seconds, why


def _drop_pyc(copy: Path, rel: str) -> None:
    p = copy / rel
    for pyc in (p.parent / "__pycache__").glob(p.stem + ".*.pyc"):
        pyc.unlink()


def try_mutant(m: Mutant, copy: Path, original: str, timeout: float, with_kills: bool) -> None:
    code = materialise(m, original)
    if code is None:
        m.outcome = "error"
        m.killed_by = "cosmic-ray made no change"
        return
    target = copy / m.path
    try:
        target.write_text(code, encoding="utf-8")
        _drop_pyc(copy, m.path)
        m.outcome, m.seconds, m.killed_by = run_tests(command_for(m.module, copy, with_kills), copy, timeout)
    finally:
        target.write_text(original, encoding="utf-8")
        _drop_pyc(copy, m.path)


def wilson(k: int, n: int, z: float = 1.96) -> tuple[float, float]:
    if n == 0:
        return (0.0, 1.0)
    p = k / n
    d = 1 + z * z / n
    c = (p + z * z / (2 * n)) / d
    h = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / d
    return (max(0.0, c - h), min(1.0, c + h))


def dedupe_and_sample(pool: list[Mutant], source: str, n: int, seed: str) -> list[Mutant]:
    """Draw ``n`` distinct mutants (by mutated code) in a seeded order; ``n <= 0`` takes the pool."""
    order = list(range(len(pool)))
    random.Random(seed).shuffle(order)
    seen: set[int] = set()
    out = []
    for i in order:
        m = pool[i]
        code = materialise(m, source)
        if code is None:
            continue
        h = hash(code)
        if h in seen:
            continue
        seen.add(h)
        out.append(m)
        if 0 < n <= len(out):
            break
    return out


def refind(old: dict, source: str) -> Mutant | None:
    """The mutant of the current ``source`` with ``old``'s operator and changed lines, nearest its line."""
    pool = [m for m in enumerate_pool(old["module"], source) if m.operator == old["operator"]]
    lines = source.split("\n")
    want = old["removed"][:1]
    cands = [m for m in pool if want and lines[m.line - 1] == want[0]]
    cands.sort(key=lambda m: abs(m.line - old["line"]))
    for m in cands:
        materialise(m, source)
        if m.removed == old["removed"] and m.added == old["added"]:
            return m
    return None


def summarise(mutants: list[Mutant], modules: list[str], pools: dict[str, int]) -> dict:
    table = {}
    for mod in modules:
        ms = [m for m in mutants if m.module == mod]
        tested = [m for m in ms if m.outcome in ("killed", "survived", "timeout")]
        surv = sum(m.outcome == "survived" for m in tested)
        lo, hi = wilson(surv, len(tested))
        table[mod] = dict(
            pool=pools.get(mod),
            tested=len(tested),
            killed=sum(m.outcome == "killed" for m in tested),
            timeout=sum(m.outcome == "timeout" for m in tested),
            survived=surv,
            gone=sum(m.outcome == "gone" for m in ms),
            survival_rate=(surv / len(tested)) if tested else None,
            wilson95=[lo, hi],
        )
    return table


def _print_table(table: dict) -> None:
    print(f"\n{'module':<12}{'pool':>6}{'tested':>8}{'killed':>8}{'timeout':>8}{'survived':>9}  rate   (95% CI)")
    for mod, r in table.items():
        rate = "  -  " if r["survival_rate"] is None else f"{100 * r['survival_rate']:5.1f}%"
        lo, hi = r["wilson95"]
        pool = "-" if r["pool"] is None else r["pool"]
        print(
            f"{mod:<12}{pool:>6}{r['tested']:>8}{r['killed']:>8}{r['timeout']:>8}{r['survived']:>9}  {rate}"
            f"  ({100 * lo:.0f}-{100 * hi:.0f}%)"
        )


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--modules", nargs="+", default=list(MODULES), choices=list(MODULES))
    ap.add_argument(
        "--sample",
        nargs="+",
        default=["20"],
        help="mutants per module: N for every module and/or MODULE=N for one (0: the whole pool)",
    )
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--timeout", type=float, default=None, help="seconds per test run (default 3 x baseline + 30)")
    ap.add_argument("--json", type=Path, default=None, help="write every mutant and the table here")
    ap.add_argument("--rerun", type=Path, default=None, help="re-test the survivors listed in this earlier --json")
    ap.add_argument(
        "--without-kills", action="store_true", help=f"leave {KILLS_FILE} out of the test commands (the 'before' run)"
    )
    ap.add_argument("--workdir", type=Path, default=Path(tempfile.gettempdir()) / "mut")
    ap.add_argument("--keep", action="store_true", help="keep the copy of the tree")
    ap.add_argument("--list", action="store_true", help="only print the pool sizes per operator family")
    args = ap.parse_args(argv)
    _require_cosmic_ray()
    with_kills = not args.without_kills
    sample = _parse_sample(args.sample)

    args.workdir.mkdir(parents=True, exist_ok=True)
    copy = Path(tempfile.mkdtemp(prefix="run-", dir=args.workdir))
    if copy.resolve().is_relative_to(ROOT):
        raise SystemExit(f"--workdir must be outside the source tree {ROOT}; got {args.workdir}")
    print(f"copy: {copy}", flush=True)
    t_start = time.perf_counter()
    try:
        copy_tree(copy)
        old = json.loads(args.rerun.read_text()) if args.rerun else None
        modules = args.modules
        if old is not None:
            modules = [mod for mod in modules if any(r["module"] == mod for r in old["mutants"])]
        mutants: list[Mutant] = []
        pools: dict[str, int] = {}
        baselines: dict[str, float] = {}
        timeouts: dict[str, float] = {}
        for mod in modules:
            path = MODULES[mod][0]
            source = (copy / path).read_text(encoding="utf-8")
            pool = enumerate_pool(mod, source)
            pools[mod] = len(pool)
            if args.list:
                fam: dict[str, int] = {}
                for m in pool:
                    key = re.sub(r"_\w+$", "", m.operator.split("/")[1])
                    fam[key] = fam.get(key, 0) + 1
                print(mod, len(pool), dict(sorted(fam.items())))
                continue
            cmd = command_for(mod, copy, with_kills)
            outcome, secs, why = run_tests(cmd, copy, timeout=args.timeout or 1800)
            if outcome != "survived":
                raise SystemExit(f"the unmutated tests of {mod} do not pass ({outcome}: {why}); command: {cmd}")
            baselines[mod] = secs
            timeouts[mod] = args.timeout or max(60.0, 3.0 * secs + 30.0)
            if old is not None:
                chosen = []
                for rec in old["mutants"]:
                    if rec["module"] != mod or rec["outcome"] != "survived":
                        continue
                    m = refind(rec, source)
                    if m is None:
                        gone = Mutant(**{k: rec[k] for k in Mutant.__dataclass_fields__ if k in rec})
                        gone.outcome = "gone"
                        mutants.append(gone)
                    else:
                        chosen.append(m)
            else:
                chosen = dedupe_and_sample(pool, source, sample.get(mod, sample["*"]), f"{args.seed}:{mod}")
            print(
                f"\n[{mod}] pool {len(pool)}, testing {len(chosen)}; baseline {secs:.1f} s, timeout "
                f"{timeouts[mod]:.0f} s; {' '.join(cmd[3:])}",
                flush=True,
            )
            for i, m in enumerate(chosen, 1):
                try_mutant(m, copy, source, timeouts[mod], with_kills)
                print(
                    f"  {i:3d}/{len(chosen)} {m.outcome:<8} {m.seconds:6.1f}s  L{m.line:<5} {m.operator.split('/')[1]:<44}"
                    f" {m.killed_by[:60]}",
                    flush=True,
                )
                if m.outcome == "survived":
                    print("      " + "\n      ".join(m.diff.splitlines()[2:]), flush=True)
                mutants.append(m)
        if args.list:
            return 0
        table = summarise(mutants, modules, pools)
        _print_table(table)
        wall = time.perf_counter() - t_start
        print(f"\nwall time {wall / 60:.1f} min")
        if args.json:
            args.json.parent.mkdir(parents=True, exist_ok=True)
            args.json.write_text(
                json.dumps(
                    dict(
                        config=dict(
                            modules=modules,
                            sample={mod: sample.get(mod, sample["*"]) for mod in modules},
                            seed=args.seed,
                            timeout=args.timeout,
                            rerun=str(args.rerun) if args.rerun else None,
                            with_kills=with_kills,
                            cosmic_ray=_cr_version(),
                            wall_seconds=wall,
                        ),
                        baselines=baselines,
                        timeouts=timeouts,
                        commands={mod: " ".join(command_for(mod, copy, with_kills)[3:]) for mod in modules},
                        table=table,
                        mutants=[asdict(m) for m in mutants],
                    ),
                    indent=1,
                )
            )
            print(f"wrote {args.json}")
        return 0
    finally:
        if not args.keep:
            shutil.rmtree(copy, ignore_errors=True)


def _parse_sample(tokens: list[str]) -> dict[str, int]:
    out = {"*": 20}
    for tok in tokens:
        key, _, val = tok.rpartition("=")
        if key and key not in MODULES:
            raise SystemExit(f"--sample: unknown module {key!r} in {tok!r}; expected one of {sorted(MODULES)}")
        try:
            out[key or "*"] = int(val)
        except ValueError:
            raise SystemExit(f"--sample: expected N or MODULE=N with an integer N, got {tok!r}") from None
    return out


def _cr_version() -> str:
    from importlib.metadata import version

    return version("cosmic-ray")


if __name__ == "__main__":
    sys.exit(main())
