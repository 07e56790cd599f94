"""The docs site shows its formulas without a network: TeX becomes MathML at build time.

* docs/hooks/tex_mathml.py turns arithmatex's ``\\(...\\)``/``\\[...\\]``, the docstrings'
  ``:math:`` roles and ``.. math::`` blocks into MathML; a formula it cannot convert stops the build
  with the page and the formula (checked on a throw-away mkdocs project).
* The built site: no script from another host, no TeX left in the text, every arithmatex wrapper
  holds one ``<math>``, and a formula of docs/concepts/kernels.md has the MathML tree TeX means
  (written out by hand below).
* Headless Chromium, with every host name unresolvable, lays the formulas out as MathML (fractions
  stacked, superscripts raised, no TeX in the rendered text); skipped when chromium is absent.
"""
from __future__ import annotations

import importlib.util
import os
import re
import subprocess
import sys
import xml.etree.ElementTree as ET
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
HOOK = ROOT / "docs" / "hooks" / "tex_mathml.py"

_missing = [m for m in ("mkdocs", "material", "mkdocstrings", "latex2mathml")
            if importlib.util.find_spec(m) is None]
pytestmark = pytest.mark.skipif(
    bool(_missing), reason=f"the docs toolchain is not installed ({', '.join(_missing)}); "
                           'pip install -e ".[docs]"')

sys.path.insert(0, str(ROOT / "tools"))              # tools/ is the repository's, not an installed package
import docs_math_check as check  # noqa: E402  (stdlib only at import)

needs_chromium = pytest.mark.skipif(check.chromium_executable() is None,
                                    reason="chromium is not installed (apt-get install chromium)")


@pytest.fixture(scope="module")
def tm():
    spec = importlib.util.spec_from_file_location("kn_docs_tex_mathml", HOOK)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def shape(element: ET.Element):
    """``(tag, text)`` for a token, ``(tag, [children])`` otherwise; attributes left out."""
    tag = element.tag.rpartition("}")[2]
    if len(element) == 0:
        return tag, (element.text or "").strip()
    return tag, [shape(child) for child in element]


def parse(mathml: str) -> ET.Element:
    root = ET.fromstring(mathml)
    assert root.tag.rpartition("}")[2] == "math"
    return root


def elements(root: ET.Element, tag: str) -> list[ET.Element]:
    """``root``'s descendants (and itself) named ``tag``, whatever their namespace."""
    return [e for e in root.iter() if e.tag.rpartition("}")[2] == tag]


def content(root: ET.Element) -> ET.Element:
    """The presentation tree inside ``<semantics>`` (its first child)."""
    semantics = root[0]
    assert semantics.tag.endswith("semantics") and semantics[1].tag.endswith("annotation")
    return semantics[0]


# --------------------------------------------------------------------------- the converter
def test_fraction_is_an_mfrac_and_keeps_its_tex(tm):
    root = parse(tm.tex_to_mathml(r"\frac{a}{b}", display=True))
    assert root.get("display") == "block"
    assert shape(content(root)) == ("mrow", [("mfrac", [("mrow", [("mi", "a")]), ("mrow", [("mi", "b")])])])
    annotation = root[0][1]
    assert annotation.get("encoding") == "application/x-tex" and annotation.text == r"\frac{a}{b}"
    assert parse(tm.tex_to_mathml("x")).get("display") == "inline"


@pytest.mark.parametrize("tex, reason", [
    (r"x + \foo y", r"does not know '\\foo'"),     # unknown command: latex2mathml keeps it as text
    (r"\frac{a}", "<mfrac> needs 2 children, got 1"),         # missing argument
    (r"\begin{aligned} a &= b \end{aligned}", "alignment '&'"),
    (r"a \\ b", "line breaks"),
    (r"\boxed{x}", "<menclose>, which is not MathML Core"),
    (r"x_", "latex2mathml failed"),
])
def test_unconvertible_formula_raises_with_formula_and_reason(tm, tex, reason):
    with pytest.raises(tm.MathConversionError) as info:
        tm.tex_to_mathml(tex)
    assert isinstance(info.value, ValueError)
    assert reason in str(info.value) and repr(tex) in str(info.value)


def test_mathml_core_rewrites(tm):
    def tree(tex, display=False):
        return content(parse(tm.tex_to_mathml(tex, display)))
    # mathvariant is ignored by MathML Core: styled letters are Unicode code points
    assert tree(r"\mathbf 1")[0].text == "\U0001D7CF"          # MATHEMATICAL BOLD DIGIT ONE
    assert tree(r"\mathbb{R}")[0].text == "\u211D"             # DOUBLE-STRUCK CAPITAL R
    assert tree(r"\mathcal N")[0].text == "\U0001D4A9"         # MATHEMATICAL SCRIPT CAPITAL N
    assert elements(tree(r"\boldsymbol{\alpha}"), "mi")[0].text == "\U0001D736"   # BOLD ITALIC SMALL ALPHA
    # limits of \min go under the operator in display style, as a subscript inline
    under = tree(r"\min_v J", display=True)[0]
    assert shape(under)[0] == "munder" and under[0].get("movablelimits") == "true" and under[0].text == "min"
    # \hat is TeX's small accent, \widehat stretches; \sim is the tilde operator
    hat = tree(r"\hat T")[0]
    assert shape(hat)[0] == "mover" and hat.get("accent") == "true" and hat[1].text == "\u02C6"
    assert tree(r"\widehat{T}")[0][1].text == "^"
    assert shape(tree(r"a \sim b")) == ("mrow", [("mi", "a"), ("mo", "\u223C"), ("mi", "b")])
    # \big\| : the delimiter command is resolved to U+2016 (latex2mathml leaves "\|"), and a sized
    # operator under a script is wrapped in an mrow (Chromium keeps it small otherwise)
    norm = tree(r"\big\| x \big\|^2")
    assert shape(norm) == ("mrow", [("mo", "\u2016"), ("mi", "x"),
                                    ("msup", [("mrow", [("mo", "\u2016")]), ("mn", "2")])])
    assert [(mo.get("minsize"), mo.get("stretchy")) for mo in elements(norm, "mo")] == [("1.2em", "true")] * 2
    # bare delimiters keep their size (TeX stretches only \left...\right); capital Greek is upright
    assert [mo.get("stretchy") for mo in elements(tree(r"\lvert\Delta k\rvert^{2}"), "mo")] == ["false"] * 2
    assert elements(tree(r"\Delta k"), "mi")[0].get("mathvariant") == "normal"
    # TeX's unary sign: after an opening fence or a relation, not after a closing one
    assert [mo.get("form") for mo in elements(tree(r"[-1, 1] = -(a) - b"), "mo") if mo.text == "\u2212"] \
        == ["prefix", "prefix", None]
    # | and / are ordinary symbols in TeX: no operator space either side
    assert {(mo.get("lspace"), mo.get("rspace")) for mo in elements(tree(r"|x| / 2"), "mo")} == {("0", "0")}
    # named MathML 3 spaces become lengths: \! is -3/18 em
    assert tree(r"a\!b")[1].get("width") == "-0.1667em"


def test_convert_html_replaces_every_kind_and_lists_every_failure(tm):
    page = ('<p>A <span class="arithmatex">\\(x^2\\)</span> and :math:<code>\\alpha &lt; 1</code>.</p>\n'
            '<div class="arithmatex">\\[\\frac{a}{b}\\]</div>\n<p>.. math::</p>\n'
            '<div class="highlight"><pre><span></span><code>y = 1\n</code></pre></div>')
    html, count = tm.convert_html(page, "demo.md")
    assert count == 4 and html.count("<math ") == 4
    assert "\\(" not in html and ":math:" not in html and ".. math::" not in html
    assert "<mo>&lt;</mo>" in html and "<annotation encoding=\"application/x-tex\">\\alpha &lt; 1" in html
    bad = '<span class="arithmatex">\\(\\foo\\)</span> <span class="arithmatex">\\(\\frac{a}\\)</span>'
    with pytest.raises(tm.MathConversionError, match=r"demo\.md: 2 formula\(s\)") as info:
        tm.convert_html(bad, "demo.md")
    assert r"'\\foo'" in str(info.value) and r"'\\frac{a}'" in str(info.value)


def test_build_stops_on_a_formula_it_cannot_convert(tmp_path):
    """End to end on a throw-away project: mkdocs exits non-zero and names the page and formula."""
    (tmp_path / "docs").mkdir()
    (tmp_path / "docs" / "index.md").write_text("# Home\n\nFine $x^2$, broken $\\foo x$.\n")
    (tmp_path / "mkdocs.yml").write_text(
        "site_name: t\ntheme: mkdocs\nmarkdown_extensions:\n  - pymdownx.arithmatex:\n      generic: true\n"
        f"hooks:\n  - {HOOK.as_posix()}\n")
    proc = subprocess.run([sys.executable, "-m", "mkdocs", "build", "--strict", "-d", str(tmp_path / "site")],
                          cwd=tmp_path, capture_output=True, text=True, timeout=120,
                          env={**os.environ, "NO_MKDOCS_2_WARNING": "1"})
    assert proc.returncode != 0
    assert "index.md: 1 formula(s) cannot be rendered" in proc.stderr
    assert r"'\\foo x'" in proc.stderr and "Traceback" not in proc.stderr


# --------------------------------------------------------------------------- the built site
@pytest.fixture(scope="module")
def site(tmp_path_factory):
    out = tmp_path_factory.mktemp("docs-math") / "site"
    check.build_site(out)
    return out


@pytest.fixture(scope="module")
def scan(site):
    return check.scan_site(site)


def test_no_script_from_the_network(scan):
    assert {page: r["remote_scripts"] for page, r in scan.items() if r["remote_scripts"]} == {}


def test_no_tex_left_and_every_formula_is_mathml(site, scan):
    assert {page: r["raw_tex"] for page, r in scan.items() if r["raw_tex"]} == {}
    with_math = {page for page, r in scan.items() if r["math"]}
    # the concept pages, the studies and the API pages that document formulas
    assert {"concepts/kernels/index.html", "concepts/kernel-edmd/index.html", "api/optimize/index.html",
            "api/kernels/index.html", "studies/tank/index.html"} <= with_math
    for page in with_math:
        html = (site / page).read_text(encoding="utf-8")
        wrappers = re.findall(r'<(span|div) class="arithmatex">(<math )?', html)
        assert wrappers and all(m for _, m in wrappers), f"{page}: an arithmatex wrapper without <math>"
        assert html.count("<math ") == len(wrappers), page
        assert not re.search(r'class="arithmatex">\s*\\[(\[]', html), page


def test_no_math_role_shown_verbatim_in_code(scan):
    """A numpydoc type field written as a sentence shows its :math: role as code."""
    assert {page: r["roles_in_code"] for page, r in scan.items() if r["roles_in_code"]} == {}


def test_known_equation_has_the_tree_tex_means(site):
    tex = r"\kappa(x, x') = (x^\top x')\; \phi\!\left(\frac{|x - x'|}{\sigma}\right)"
    assert tex in (ROOT / "docs" / "concepts" / "kernels.md").read_text()
    html = (site / "concepts" / "kernels" / "index.html").read_text(encoding="utf-8")
    blocks = [m for m in re.findall(r'<div class="arithmatex">(<math .*?</math>)</div>', html, re.S)
              if f">{tex}</annotation>" in m]
    assert len(blocks) == 1
    root = parse(blocks[0])
    assert root.get("display") == "block"
    prime = ("msup", [("mi", "x"), ("mi", "\u2032")])                   # x' = x^{\prime}
    assert shape(content(root)) == ("mrow", [
        ("mi", "\u03BA"), ("mo", "("), ("mi", "x"), ("mo", ","), prime, ("mo", ")"), ("mo", "="),
        ("mo", "("), ("msup", [("mi", "x"), ("mo", "\u22A4")]), prime, ("mo", ")"),
        ("mspace", ""), ("mi", "\u03D5"), ("mspace", ""),                  # \; \phi \!
        ("mrow", [("mo", "("),
                  ("mfrac", [("mrow", [("mo", "|"), ("mi", "x"), ("mo", "\u2212"), prime, ("mo", "|")]),
                             ("mrow", [("mi", "\u03C3")])]),
                  ("mo", ")")])])
    spaces = [e.get("width") for e in elements(root, "mspace")]
    assert spaces == ["0.278em", "-0.1667em"]          # \; = 5/18 em, \! = -3/18 em (18 mu = 1 em)
    fences = [e for e in elements(root, "mo") if e.get("fence") == "true"]
    assert [f.get("stretchy") for f in fences] == ["true", "true"]      # \left( ... \right)


def test_formula_in_a_heading_is_mathml_in_the_table_of_contents(site):
    html = (site / "concepts" / "kernel-sos" / "index.html").read_text(encoding="utf-8")
    links = re.findall(r'<a href="#choosing-nu-visibly" class="md-nav__link">(.*?)</a>', html, re.S)
    assert links and all("<math " in link and "\\(" not in link for link in links)


# --------------------------------------------------------------------------- Chromium
@needs_chromium
def test_probe_detects_raw_tex_and_flat_fractions(tmp_path):
    """Control: the rendering check fails on a page that still shows TeX."""
    page = tmp_path / "raw.html"
    page.write_text("<!doctype html><html><body><p>\\(\\alpha^2\\)</p>"
                    "<math><mfrac><mi>a</mi><mi>b</mi></mfrac></math></body></html>")
    result = check.render_page(page)
    assert result["mfrac"] == result["mfrac_stacked"] == 1 and result["math_layout"] == 1
    assert result["raw_tex"] == ["\\(\\alpha^2\\)"]
    with pytest.raises(check.DocsMathError, match="TeX in the rendered text"):
        check.check_render("raw.html", result, expected_math=1)


@needs_chromium
@pytest.mark.parametrize("page", ["concepts/kernel-edmd/index.html", "concepts/kernel-sos/index.html",
                                  "api/optimize/index.html"])
def test_chromium_lays_out_the_formulas_offline(site, scan, page):
    result = check.render_page(site / page)
    check.check_render(page, result, scan[page]["math"])
    html = (site / page).read_text(encoding="utf-8")
    assert result["mfrac"] == html.count("<mfrac") > 0          # the checks are not vacuous
    assert result["msup"] == html.count("<msup") > 0
    # only the copy of the table of contents hidden at this width may have no box
    toc = "".join(re.findall(r'class="md-nav__link">(.*?)</a>', html, re.S))
    assert all(f">{tex}</annotation>" in toc for tex in result["not_shown"]), result["not_shown"]
