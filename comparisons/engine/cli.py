"""What ``kncontrol compare`` and ``kncontrol suite`` run (``kncontrol/cli.py`` imports this lazily).

Every argument is checked before any work starts; a bad one raises
:class:`UsageError` naming it (the CLI prints it as a usage error, exit status 2).
"""
from __future__ import annotations

from pathlib import Path

from kncontrol._deprecation import deprecated_alias
from kncontrol._validation import check_writable_folder

__all__ = ["UsageError", "run_from_cli", "run_suite_from_cli", "list_benchmarks"]


class UsageError(ValueError):
    """A command-line argument that cannot be run; the CLI turns it into a usage message."""


def list_benchmarks() -> str:
    """``kncontrol compare --list``: the registered benchmarks, one a line."""
    from comparisons.engine.registry import BENCHMARKS

    lines = [f"{name:16s} {BENCHMARKS.description(name)}" for name in BENCHMARKS]
    lines.append("or path/to/file.py:function — a function of yours that returns a comparisons.Benchmark")
    return "\n".join(lines)


def _keys(args):
    """The ``--strategies`` / ``--only`` keys and the flag that gave them."""
    given = [(f, v) for f, v in (("--strategies", args.strategies), ("--only", args.only)) if v is not None]
    if len(given) > 1:
        raise UsageError("--only is an alias of --strategies: give one of them")
    if not given:
        return None, None
    flag, text = given[0]
    if flag == "--only":
        deprecated_alias("--only", "--strategies", stacklevel=3)
    keys = [k.strip() for k in text.split(",") if k.strip()]
    return flag, keys


def _check_common(args):
    if getattr(args, "dask", None) is not None and not args.dask.strip():
        raise UsageError(f"--dask: expected a scheduler address (e.g. tcp://host:8786); got {args.dask!r}")
    for flag, folder in (("--out", args.out), ("--cache", args.cache)):
        if folder is not None:
            try:
                check_writable_folder(folder, flag)
            except ValueError as exc:
                raise UsageError(str(exc)) from None


def run_from_cli(args) -> int:
    """Run ``kncontrol compare`` from parsed arguments.

    A bad argument raises :class:`UsageError` naming it: a target that is not a registered
    name or a loadable ``file.py:function`` returning a Benchmark; an empty or unknown
    ``--strategies``/``--only``; ``--extended`` with a key list; a malformed ``--sweep``; an
    empty ``--dask`` address; an ``--out``/``--cache`` folder that cannot be written.
    """
    from comparisons.engine.targets import BenchmarkTargetError, load_target
    from comparisons.engine.outputs import parse_sweep
    from comparisons.engine.strategies import strategy_set

    if args.list:
        print(list_benchmarks())
        return 0
    if args.model is None:
        raise UsageError("benchmark: expected a registered name (see --list) or path/to/file.py:function")
    flag, keys = _keys(args)
    if flag is not None and not keys:
        given = args.strategies if flag == "--strategies" else args.only
        raise UsageError(f"{flag}: expected a comma-separated list of strategy keys; got {given!r}")
    if keys and args.extended:
        raise UsageError(f"--extended adds the extended (relift) rows to the default table; with {flag}, list "
                         "the rows you want instead")
    if args.sweep is not None:
        try:
            parse_sweep(args.sweep)
        except ValueError as exc:
            raise UsageError(str(exc)) from None
    _check_common(args)
    robust = getattr(args, "robustness", False)
    for option, val in (("--perturb", getattr(args, "perturb", None)),
                        ("--robustness-plants", getattr(args, "robustness_plants", None))):
        if val is not None and not robust:
            raise UsageError(f"{option} sets the robustness columns: add --robustness")
    try:
        bench = load_target(args.model)
    except BenchmarkTargetError as exc:
        raise UsageError(str(exc)) from None
    if robust and bench.plant_factory is None:
        raise UsageError(f"--robustness: benchmark {bench.name!r} has no plant_factory and nominal_params (give "
                         "them to its Benchmark)")
    if keys:
        known = [s.key for s in strategy_set(bench)]
        bad = sorted(set(keys) - set(known))
        if bad:
            raise UsageError(f"{flag}: unknown strategy key(s) {bad}; expected a comma-separated subset of {known}")
    out = args.out if args.out is not None else f"results/compare-{bench.name}"
    if args.out is None:
        try:
            check_writable_folder(out, "--out")
        except ValueError as exc:
            raise UsageError(str(exc)) from None
    kwargs = dict(strategies="default" if keys is None else keys, workers=args.workers, dask=args.dask,
                  cache=args.cache, peers=args.peers, extended=args.extended, orbits=args.orbits, steps=args.steps,
                  m=args.m, n_candidates=args.candidates, figures=not args.no_figures,
                  full_propagator=args.full_propagator, regularization=args.regularization)
    if robust:
        kwargs.update(robustness=True, perturb=0.1 if args.perturb is None else args.perturb,
                      robustness_plants=16 if args.robustness_plants is None else args.robustness_plants)
    if args.sweep is not None:
        from comparisons.engine.sweep import sweep

        sweep(parse_sweep(args.sweep), out, bench, **kwargs)
        return 0
    from comparisons.engine.api import compare

    res = compare(bench, out=out, seed=args.seed, **kwargs)
    print(res.to_markdown())
    print(f"[compare] wrote {Path(out) / 'table.md'}, table.csv, results.json, "
          f"{'' if args.no_figures else 'orbits.png, '}run.log, run_log.json ({res.seconds['total']:.1f} s)")
    return 0


def run_suite_from_cli(args) -> int:
    """Run ``kncontrol suite`` from parsed arguments (``--benchmarks`` checked before any work)."""
    from comparisons.engine.outputs import parse_sweep
    from comparisons.engine.suite import run_suite
    from comparisons.engine.targets import BenchmarkTargetError, load_target

    _check_common(args)
    names = None
    if args.benchmarks is not None:
        names = [n.strip() for n in args.benchmarks.split(",") if n.strip()]
        if not names:
            raise UsageError(f"--benchmarks: expected a comma-separated list of benchmark names; got "
                             f"{args.benchmarks!r}")
        for n in names:
            try:
                load_target(n)
            except BenchmarkTargetError as exc:
                raise UsageError(f"--benchmarks: {exc}") from None
    robust = bool(getattr(args, "robustness", False))
    for option, val in (("--perturb", getattr(args, "perturb", None)),
                        ("--robustness-plants", getattr(args, "robustness_plants", None))):
        if val is not None and not robust:
            raise UsageError(f"{option} sets the robustness columns: add --robustness")
    seeds = None
    if getattr(args, "seeds", None) is not None:
        try:
            seeds = parse_sweep(f"seeds={args.seeds}")
        except ValueError:
            raise UsageError(f"--seeds must look like A:B with 0 <= A < B (e.g. 0:5); got {args.seeds!r}") from None
        if robust:
            raise UsageError("--seeds aggregates the cost columns over seeds; run --robustness without --seeds")
    out = args.out
    common = dict(out=out, workers=args.workers, dask=args.dask, cache=args.cache, orbits=args.orbits,
                  steps=args.steps, m=args.m, n_candidates=args.candidates)
    if seeds is not None:
        from comparisons.engine.suite import sweep_suite

        sw = sweep_suite(seeds, names, figures=not args.no_figures, **common)
        print(sw.to_markdown())
        print(f"[suite] {sw.throughput()}")
        print(f"[suite] wrote {Path(out) / 'suite_sweep.md'}, suite_sweep.json, suite_log.json and one folder per "
              f"benchmark (sweep.md, sweep.json, seed-*/) ({sw.seconds['total']:.1f} s)")
        return 0
    if robust:
        common.update(robustness=True, perturb=0.1 if args.perturb is None else args.perturb,
                      robustness_plants=16 if args.robustness_plants is None else args.robustness_plants)
    res = run_suite(names, figures=not args.no_figures, **common)
    print(res.to_markdown())
    print(f"[suite] wrote {Path(out) / 'suite.md'}, suite.csv, suite.json, "
          f"{'' if args.no_figures else 'suite.png, '}and one folder per benchmark ({res.seconds['total']:.1f} s)")
    return 0
