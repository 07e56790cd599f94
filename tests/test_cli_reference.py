"""The CLI reference page is generated from the argparse parser: the committed docs/cli.md must be
what kncontrol.cli.cli_reference() writes today, and it must state the defaults the CLI really uses."""
import argparse
from pathlib import Path

from kncontrol.cli import build_parser, cli_reference

ROOT = Path(__file__).resolve().parents[1]


def test_the_committed_cli_page_is_the_generated_one():
    committed = (ROOT / "docs" / "cli.md").read_text(encoding="utf-8")
    assert committed == cli_reference(), "docs/cli.md is stale: run `python -m kncontrol.cli --write-reference`"


def test_every_option_of_every_command_is_on_the_page_with_its_real_default():
    text = cli_reference()
    parser = build_parser()
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    for name, p in sub.choices.items():
        section = text.split(f"## `kncontrol {name}`", 1)[1].split("\n## ", 1)[0]
        for a in p._actions:
            for flag in a.option_strings:
                if flag not in ("-h", "--help"):
                    assert f"`{flag}`" in section, (name, flag)
            if a.option_strings and a.nargs != 0 and a.default is not None:
                row = next(ln for ln in section.splitlines() if ln.startswith(f"| `{a.option_strings[0]}`"))
                assert f"| `{a.default}` |" in row, (name, a.option_strings, row)
    # the synthesis budget the CLI passes (what --help used to misstate)
    compare = sub.choices["compare"]
    assert compare.parse_args(["cstr"]).candidates == 512
    assert "max(16, N/8)" in text and "n_candidates='auto'" in text
