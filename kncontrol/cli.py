"""The ``kncontrol`` command line.

``kncontrol models`` lists the registered plants; ``kncontrol study NAME``
runs a paper study; ``kncontrol compare NAME`` (or ``path/to/file.py:function``)
builds a benchmark's comparison table and ``kncontrol suite`` runs every
registered benchmark.
Every command imports its machinery lazily so that ``--help`` is instant.
"""
from __future__ import annotations

import argparse
import sys

STUDIES = {
    "tank": "comparisons.studies.tank",
    "cstr-synthesis": "comparisons.studies.cstr_synthesis",
    "landau-stuart": "comparisons.studies.landau_stuart",
}


def _int_at_least(low: int, what: str):
    """An argparse type: an integer ``>= low``, refused as ``expected <what>, got ...``."""
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}") from None
        if value < low:
            raise argparse.ArgumentTypeError(f"expected {what}, got {value}")
        return value
    return parse


_positive_int = _int_at_least(1, "a positive integer")
_nonneg_int = _int_at_least(0, "a non-negative integer")


def _ridge(text: str):
    if text == "auto":
        return text
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected 'auto' or a positive number, got {text!r}") from None
    if not (value > 0 and value < float("inf")):
        raise argparse.ArgumentTypeError(f"expected 'auto' or a positive finite number, got {text!r}")
    return value


def _fraction(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number in [0, 1), got {text!r}") from None
    if not 0.0 <= value < 1.0:
        raise argparse.ArgumentTypeError(f"expected a number in [0, 1), got {text!r}")
    return value


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="kncontrol",
        description="Koopman-Nemytskii controller synthesis: studies, comparison tables and exports.")
    from kncontrol import __version__

    p.add_argument("--version", action="version", version=f"kncontrol {__version__}")
    sub = p.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True

    sub.add_parser("models", help="list the registered plant models")
    _add_study(sub)
    _add_compare(sub)
    _add_suite(sub)
    return p


def _add_study(sub) -> None:
    """``kncontrol study NAME``."""
    st = sub.add_parser("study", help="run a study of the paper (tank, cstr-synthesis, landau-stuart)")
    st.add_argument("name", choices=sorted(STUDIES), help="which study")
    st.add_argument("--out", default=None, help="output folder (default: results/<name>)")
    st.add_argument("--seed", type=_nonneg_int, default=0, help="random seed (default 0)")
    st.add_argument("--m", type=_positive_int, default=1000, help="number of snapshots (default 1000)")
    st.add_argument("--no-figures", action="store_true", help="skip the PNG figures")


def _add_compare(sub) -> None:
    """``kncontrol compare BENCHMARK``."""
    cp = sub.add_parser("compare", help="side-by-side comparison table of control strategies on a benchmark",
                        description="The comparison table of a registered benchmark (see --list) or of a "
                                    "benchmark of yours: path/to/file.py:function, a function returning a "
                                    "comparisons.Benchmark.")
    cp.add_argument("model", nargs="?", default=None, metavar="BENCHMARK",
                    help="a registered name (cstr, tank, pendulum, ...; --list) or path/to/file.py:function")
    cp.add_argument("--list", action="store_true", help="list the registered benchmarks and exit")
    cp.add_argument("--out", default=None, help="output folder (default results/compare-<name>)")
    cp.add_argument("--strategies", default=None, metavar="KEYS",
                    help="comma-separated strategy keys to run (default: the benchmark's default set)")
    cp.add_argument("--only", default=None, metavar="KEYS", help="deprecated alias of --strategies (warns)")
    cp.add_argument("--peers", action="store_true",
                    help="add the peers' rows (SINDy, EDMDc, policy search) where the default leaves them out (cstr)")
    cp.add_argument("--orbits", type=_positive_int, default=None, help="initial states (default: the benchmark's, 12)")
    cp.add_argument("--steps", type=_positive_int, default=None,
                    help="closed-loop steps per orbit (default: the benchmark's, 50)")
    cp.add_argument("--seed", type=_nonneg_int, default=None, help="random seed (default: the benchmark's, 0)")
    cp.add_argument("--m", type=_positive_int, default=None,
                    help="snapshots for the learned models (default: the benchmark's, 1000)")
    cp.add_argument("--candidates", type=_positive_int, default=512, metavar="N",
                    help="candidate policies per KN synthesis row (default 512; the open-loop synthesis rows use "
                         "max(16, N/8), 64 by default). This is the CLI's own default: kncontrol.synthesize, called "
                         "from Python, defaults to n_candidates='auto'")
    cp.add_argument("--regularization", type=_ridge, default="auto", metavar="BETA",
                    help="ridge beta of the input-state (open-loop Koopman) models, InputStateKoopman(regularization=); "
                         "'auto' chooses it by leave-one-out. Raise it (e.g. 1e-8) when their fit warns that the "
                         "regularised Gram matrix is ill-conditioned")
    cp.add_argument("--workers", type=_positive_int, default=None,
                    help="local worker processes (default: min(2, CPU count))")
    cp.add_argument("--dask", default=None, metavar="ADDRESS", help="run on a dask.distributed scheduler")
    cp.add_argument("--extended", action="store_true",
                    help="also run the extended rows (cstr: the relift variants of the open-loop Koopman rows)")
    cp.add_argument("--cache", default=None, metavar="DIR",
                    help="reuse learned models and laws stored in DIR, keyed by the data hash (default: learn "
                         "everything from scratch)")
    cp.add_argument("--robustness", action="store_true",
                    help="also run every row on perturbed plants (the benchmark's plant_factory; every registered "
                         "plant has one): the columns cost_p90_perturbed, unstable_share and disk_margin "
                         "(kncontrol.robustness)")
    cp.add_argument("--perturb", type=_fraction, default=None, metavar="P",
                    help="with --robustness: each parameter scaled by a factor uniform in [1-P, 1+P] (default 0.1)")
    cp.add_argument("--robustness-plants", type=_positive_int, default=None, metavar="N",
                    help="with --robustness: perturbed plants per row (default 16)")
    cp.add_argument("--sweep", default=None, metavar="seeds=A:B", help="aggregate tables over seeds A..B-1")
    cp.add_argument("--full-propagator", action="store_true",
                    help="Koopman MPC rows on the full m x m propagator: the paper's exact rows (default: its "
                         "balanced truncation where the lifted recursion is stable)")
    cp.add_argument("--no-figures", action="store_true", help="skip the orbit figure")
    cp.set_defaults(command_parser=cp)


def _add_suite(sub) -> None:
    """``kncontrol suite``."""
    su = sub.add_parser("suite", help="every registered benchmark with its default strategies: one summary table",
                        description="Runs the benchmarks with their default strategies in one task graph and "
                                    "writes suite.md, suite.csv, suite.json, suite.png and each benchmark's table.")
    su.add_argument("--benchmarks", default=None, metavar="NAMES",
                    help="comma-separated benchmark names or file.py:function targets (default: all registered)")
    su.add_argument("--out", default="results/suite", help="output folder (default results/suite)")
    su.add_argument("--workers", type=_positive_int, default=None,
                    help="local worker processes (default: min(2, CPU count))")
    su.add_argument("--dask", default=None, metavar="ADDRESS", help="run on a dask.distributed scheduler")
    su.add_argument("--cache", default=None, metavar="DIR", help="reuse learned artefacts stored in DIR")
    su.add_argument("--orbits", type=_positive_int, default=None, help="override every benchmark's orbits")
    su.add_argument("--steps", type=_positive_int, default=None, help="override every benchmark's steps")
    su.add_argument("--m", type=_positive_int, default=None, help="override every benchmark's snapshots")
    su.add_argument("--candidates", type=_positive_int, default=512, metavar="N",
                    help="candidate policies per KN synthesis row (default 512; the open-loop synthesis rows use "
                         "max(16, N/8), 64 by default)")
    su.add_argument("--robustness", action="store_true",
                    help="also run every row of each benchmark with a plant_factory on perturbed plants: the "
                         "columns cost_p90_perturbed, unstable_share and disk_margin (as compare --robustness)")
    su.add_argument("--perturb", type=_fraction, default=None, metavar="P",
                    help="with --robustness: each parameter scaled by a factor uniform in [1-P, 1+P] (default 0.1)")
    su.add_argument("--robustness-plants", type=_positive_int, default=None, metavar="N",
                    help="with --robustness: perturbed plants per row (default 16)")
    su.add_argument("--seeds", default=None, metavar="A:B",
                    help="run every benchmark over seeds A..B-1 as one task graph (with --dask: on the cluster), "
                         "aggregate each benchmark's rows over the seeds and print the rows per second")
    su.add_argument("--no-figures", action="store_true", help="skip the figures")
    su.set_defaults(command_parser=su)


# ------------------------------------------------------------ the CLI reference
REFERENCE = "docs/cli.md"


def _cell(text) -> str:
    return " ".join(str(text).split()).replace("|", "\\|").replace("<", "&lt;").replace(">", "&gt;")


def _argument(action) -> str:
    if action.option_strings:
        flags = ", ".join(f"`{o}`" for o in action.option_strings)
        if action.nargs == 0:
            return flags
        meta = action.metavar or action.dest.upper()
        return f"{flags} `{meta}`"
    meta = action.metavar or action.dest
    if action.choices:
        meta = "{" + ",".join(map(str, action.choices)) + "}"
    return f"`{meta}`" + (" (optional)" if action.nargs == "?" else "")


def _default(action) -> str:
    if action.nargs == 0 or action.default in (None, argparse.SUPPRESS) or action.option_strings == []:
        return ""
    return f"`{action.default}`"


def cli_reference(parser: argparse.ArgumentParser | None = None) -> str:
    """The CLI reference page (Markdown), generated from the argparse parser so that it cannot drift.

    ``docs/cli.md`` is this text (tests/test_cli_reference.py checks it); regenerate it with
    ``python -m kncontrol.cli --write-reference``.

    Examples
    --------
    >>> text = cli_reference()
    >>> text.splitlines()[0], "## `kncontrol compare`" in text
    ('# Command-line reference', True)
    """
    parser = build_parser() if parser is None else parser
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    helps = {a.dest: a.help for a in sub._choices_actions}
    lines = ["# Command-line reference", "",
             "<!-- Generated from the argparse parser by kncontrol.cli.cli_reference(); do not edit by hand: "
             "run `python -m kncontrol.cli --write-reference` (tests/test_cli_reference.py checks it). -->", "",
             f"{parser.description}", "",
             "Every command imports its machinery lazily, so `--help` is instant. A bad argument is a usage "
             "error (exit status 2) that names it. `kncontrol --version` prints the version.", "",
             "| command | what it does |", "|---|---|"]
    lines += [f"| [`kncontrol {n}`](#kncontrol-{n}) | {_cell(helps.get(n, ''))} |" for n in sub.choices]
    for name, p in sub.choices.items():
        lines += ["", f"## `kncontrol {name}`", ""]
        text = p.description or helps.get(name) or ""
        if text:
            lines += [_cell(text), ""]
        actions = [a for a in p._actions if not isinstance(a, argparse._HelpAction)]
        if not actions:
            lines.append("No arguments.")
            continue
        lines += ["| argument | default | meaning |", "|---|---|---|"]
        lines += [f"| {_argument(a)} | {_default(a)} | {_cell(a.help or '')} |" for a in actions]
    return "\n".join(lines) + "\n"


def write_reference(path=REFERENCE) -> str:
    """Write :func:`cli_reference` to ``path`` (default ``docs/cli.md``) and return the path."""
    from pathlib import Path

    Path(path).write_text(cli_reference(), encoding="utf-8")
    return str(path)


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv == ["--write-reference"]:               # the maintainers' hook: regenerate docs/cli.md
        print(f"wrote {write_reference()}")
        return 0
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command == "models":
        from models import available_models, get_model

        for name in available_models():
            mod = get_model(name)
            doc = (mod.__doc__ or "").strip().splitlines()[0]
            print(f"{name:15s} {doc}")
        return 0
    if args.command == "study":
        import importlib

        from kncontrol._validation import check_writable_folder

        out = f"results/{args.name}" if args.out is None else args.out
        try:
            check_writable_folder(out, "--out")         # before the study's work, not after it
        except ValueError as exc:
            parser.error(str(exc))
        mod = importlib.import_module(STUDIES[args.name])
        mod.run(out=out, seed=args.seed, m=args.m, figures=not args.no_figures)
        return 0
    if args.command in ("compare", "suite"):
        from comparisons.engine.cli import UsageError, run_from_cli, run_suite_from_cli

        try:
            return (run_from_cli if args.command == "compare" else run_suite_from_cli)(args)
        except UsageError as exc:
            args.command_parser.error(str(exc))      # "kncontrol compare: error: ...", exit status 2
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
