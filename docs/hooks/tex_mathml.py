"""MkDocs hook: the site's TeX becomes MathML at build time, so no page needs JavaScript or a network.

``pymdownx.arithmatex`` (generic mode) leaves every formula of the Markdown pages as
``<span class="arithmatex">\\(...\\)</span>`` or ``<div class="arithmatex">\\[...\\]</div>``, and the
docstrings that mkdocstrings renders keep their numpydoc roles as ``:math:<code>...</code>`` and
``<p>.. math::</p>`` followed by a code block. This hook converts all of them (and formulas in
headings, which also appear in the table of contents) with ``latex2mathml`` into MathML Core, which
browsers render natively.

latex2mathml does not fail on everything it cannot translate: an unknown command becomes
``<mi>\\foo</mi>``, ``\\frac{a}`` an ``<mfrac>`` with one child, an alignment ``&`` malformed XML.
Every result is therefore checked (well-formed, arity of the layout elements, no backslash in a
token, only MathML Core elements, no line breaks) and the build stops with the page and the formula
when one is wrong: there is no raw-TeX fallback. Some things are rewritten so that a browser
renders them as TeX would:

* ``mathvariant`` other than ``normal`` (ignored by MathML Core) becomes the Unicode mathematical
  alphanumeric character (``\\mathbf 1`` -> U+1D7CF);
* limits of ``\\min``/``\\max``/... go under the operator in display style (``movablelimits``);
* ``\\hat``/``\\tilde`` use the small accent characters, accents sit close (``accent="true"``);
* sized delimiters (``\\big\\|``) get their character and stretch, also as a script's base; other
  delimiters (``\\lvert``, ``\\langle``) do not stretch, as in TeX;
* a sign after an operator or opening fence is unary (``[-1, 1]``); capital Greek identifiers are
  upright; ``|``, ``/`` and ``.`` get no operator space; single relation/fence characters that
  latex2mathml tags ``<mi>`` become ``<mo>``; named ``mspace`` widths become lengths.

The TeX source is kept as an ``application/x-tex`` annotation (not displayed).

Register in mkdocs.yml with ``hooks: [docs/hooks/tex_mathml.py]`` (and keep the folder out of the
site with ``exclude_docs``); docs/stylesheets/mathml.css picks an OpenType MATH font, without which a
browser cannot stretch delimiters or enlarge operators. tools/docs_math_check.py checks the
result in headless Chromium.
"""
from __future__ import annotations

import functools
import re
import unicodedata
import xml.etree.ElementTree as ET
from html import unescape

from latex2mathml.converter import convert
from mkdocs.exceptions import PluginError

__all__ = ["MathConversionError", "tex_to_mathml", "convert_html", "on_page_content"]

MATHML_NS = "http://www.w3.org/1998/Math/MathML"

# MathML Core elements (https://www.w3.org/TR/mathml-core/); anything else renders as plain text.
CORE_ELEMENTS = frozenset(
    "math semantics annotation annotation-xml mrow mi mn mo ms mtext mspace mfrac msqrt mroot mstyle "
    "merror mpadded mphantom msub msup msubsup munder mover munderover mmultiscripts mprescripts none "
    "mtable mtr mtd".split())
TOKENS = frozenset(("mi", "mn", "mo", "ms", "mtext"))
# Elements with a fixed number of children.
ARITY = {"mfrac": 2, "mroot": 2, "msub": 2, "msup": 2, "munder": 2, "mover": 2,
         "msubsup": 3, "munderover": 3}
# Operators whose limits TeX sets under them in display style (\min_x, \max_x, ...).
LIMIT_OPERATORS = frozenset(
    "min max sup inf lim liminf limsup det gcd Pr argmin argmax".split())
# Named spaces of MathML 3 (not in MathML Core), in em.
NAMED_SPACES = {f"{sign}{name}mathspace": f"{'-' if sign else ''}{n / 18:.4f}em"
                for sign in ("", "negative")
                for n, name in enumerate(("veryverythin", "verythin", "thin", "medium", "thick",
                                          "verythick", "veryverythick"), start=1)}
# mathvariant -> the name prefix of the Unicode mathematical alphanumeric characters.
VARIANT_NAMES = {
    "bold": "BOLD", "italic": "ITALIC", "bold-italic": "BOLD ITALIC", "double-struck": "DOUBLE-STRUCK",
    "bold-fraktur": "BOLD FRAKTUR", "script": "SCRIPT", "bold-script": "BOLD SCRIPT",
    "fraktur": "FRAKTUR", "sans-serif": "SANS-SERIF", "bold-sans-serif": "SANS-SERIF BOLD",
    "sans-serif-italic": "SANS-SERIF ITALIC", "sans-serif-bold-italic": "SANS-SERIF BOLD ITALIC",
    "monospace": "MONOSPACE"}
# The few characters outside the mathematical alphanumeric block (Letterlike Symbols).
VARIANT_HOLES = {"ITALIC SMALL H": "PLANCK CONSTANT", "FRAKTUR CAPITAL": "BLACK-LETTER CAPITAL"}
# Characters that TeX treats as ordinary symbols (no space either side): |x|, \|x\|, a/b, 1..n.
ORDINARY_OPERATORS = frozenset("|\N{DOUBLE VERTICAL LINE}/.")
# Delimiters: fixed size in TeX unless \left/\right or \big... (which latex2mathml marks).
FENCES = frozenset("()[]{}|\N{DOUBLE VERTICAL LINE}\N{MATHEMATICAL LEFT ANGLE BRACKET}"
                   "\N{MATHEMATICAL RIGHT ANGLE BRACKET}\N{LEFT FLOOR}\N{RIGHT FLOOR}"
                   "\N{LEFT CEILING}\N{RIGHT CEILING}")
# Signs that TeX sets as unary after an operator, relation, opening fence or punctuation, and the
# fences after which they stay binary; elements whose children are laid out as a row.
SIGNS = frozenset("\N{MINUS SIGN}+\N{PLUS-MINUS SIGN}")
CLOSERS = frozenset(")]}|\N{DOUBLE VERTICAL LINE}\N{MATHEMATICAL RIGHT ANGLE BRACKET}"
                    "\N{RIGHT FLOOR}\N{RIGHT CEILING}")
ROWS = frozenset("math mrow msqrt mstyle mtd mpadded mphantom".split())
# latex2mathml's choice of character where TeX means another one: identifiers (\sim is <mi>~</mi>)
# and non-stretchy accents (\hat, \tilde are ASCII ^ and ~, which a math font stretches to the
# base's width like \widehat; the spacing modifier letters keep TeX's small accent).
IDENTIFIER_FIXES = {"~": "\N{TILDE OPERATOR}"}
ACCENTS = frozenset("^~\N{MACRON}\N{OVERLINE}\N{DOT ABOVE}\N{DIAERESIS}\N{RIGHTWARDS ARROW}"
                    "\N{RING ABOVE}\N{CARON}\N{BREVE}\N{ACUTE ACCENT}`\N{HORIZONTAL BAR}")
ACCENT_FIXES = {"^": "\N{MODIFIER LETTER CIRCUMFLEX ACCENT}", "~": "\N{SMALL TILDE}"}

ARITHMATEX = re.compile(r'<(span|div) class="arithmatex">(.*?)</\1>', re.S)
RST_ROLE = re.compile(r":math:<code>(.*?)</code>", re.S)
RST_DIRECTIVE = re.compile(
    r'<p>\.\. math::</p>\s*<div class="highlight"><pre>(?:<span></span>)?<code>(.*?)</code></pre></div>',
    re.S)
INLINE_TEX = re.compile(r"\\\((.+?)\\\)", re.S)
TAG = re.compile(r"<[^>]+>")
DELIMITER_COMMAND = re.compile(r"\\(?:[A-Za-z]+|[^A-Za-z\s])")


class MathConversionError(PluginError, ValueError):
    """A formula that latex2mathml cannot turn into correct MathML (stops ``mkdocs build``)."""


def _local(tag: str) -> str:
    return tag.rpartition("}")[2]


def _variant_char(char: str, variant: str, tex: str) -> str:
    """``char`` in the mathematical alphabet ``variant`` (e.g. bold ``1`` -> U+1D7CF)."""
    if not char.isalnum():
        return char                     # operators and punctuation have no styled forms
    name = unicodedata.name(char, "")
    for prefix, kind in (("LATIN CAPITAL LETTER ", "CAPITAL "), ("LATIN SMALL LETTER ", "SMALL "),
                         ("GREEK CAPITAL LETTER ", "CAPITAL "), ("GREEK SMALL LETTER ", "SMALL "),
                         ("DIGIT ", "DIGIT ")):
        if name.startswith(prefix):
            styled = f"{VARIANT_NAMES[variant]} {kind}{name[len(prefix):]}"
            candidates = [f"MATHEMATICAL {styled}", styled]
            candidates += [styled.replace(k, v) for k, v in VARIANT_HOLES.items() if styled.startswith(k)]
            for candidate in candidates:
                try:
                    return unicodedata.lookup(candidate)
                except KeyError:
                    continue
    raise MathConversionError(
        f"formula {tex!r}: character {char!r} has no mathvariant={variant!r} form in Unicode, "
        "which MathML Core needs (it ignores the mathvariant attribute)")


@functools.lru_cache(maxsize=None)
def _delimiter_char(command: str) -> str | None:
    """The character of the delimiter ``command`` (``\\|`` -> U+2016), or None if it is not one."""
    try:
        tokens = [e for e in ET.fromstring(convert(command)).iter() if _local(e.tag) in TOKENS]
    except Exception:   # latex2mathml's own error classes: not a delimiter then
        return None
    text = tokens[0].text if len(tokens) == 1 else None
    return text if text and len(text) == 1 and "\\" not in text else None


def _fix_and_check(node: ET.Element, tex: str) -> None:
    """Rewrite ``node``'s subtree for MathML Core in place; raise on anything that would render wrong."""
    for child in node:
        _fix_and_check(child, tex)
    name = _local(node.tag)
    node.tag = name
    where = f"formula {tex!r}"
    if name not in CORE_ELEMENTS:
        raise MathConversionError(f"{where}: latex2mathml produced <{name}>, which is not MathML Core "
                                  "and would not render in a browser; rewrite the formula without it")
    if name == "merror":
        raise MathConversionError(f"{where}: latex2mathml reported an error (<merror>)")
    if name in ARITY and len(node) != ARITY[name]:
        raise MathConversionError(f"{where}: <{name}> needs {ARITY[name]} children, got {len(node)} "
                                  "(a missing argument, e.g. \\frac{a} or x^{} ?)")
    if name == "mspace":
        if "linebreak" in node.attrib:
            raise MathConversionError(f"{where}: line breaks (\\\\) are not rendered by MathML Core; "
                                      "split the formula into several")
        width = node.get("width")
        if width in NAMED_SPACES:
            node.set("width", NAMED_SPACES[width])
    if name in TOKENS:
        text = node.text or ""
        if name == "mo" and DELIMITER_COMMAND.fullmatch(text.strip()):
            text = _delimiter_char(text.strip()) or text      # \big\| : latex2mathml keeps "\|"
        if "\\" in text:
            raise MathConversionError(f"{where}: latex2mathml does not know {text!r} (left as text)")
        variant = node.attrib.pop("mathvariant", None)
        if variant == "normal" and name == "mi":
            node.set("mathvariant", "normal")       # the one value MathML Core keeps (upright mi)
        elif variant not in (None, "normal"):
            if variant not in VARIANT_NAMES:
                raise MathConversionError(f"{where}: mathvariant={variant!r} is not supported")
            text = "".join(_variant_char(c, variant, tex) for c in text)
        if name == "mi":
            text = IDENTIFIER_FIXES.get(text, text)
            if len(text) == 1 and "\u0391" <= text <= "\u03A9":   # GREEK CAPITAL LETTER ALPHA..OMEGA
                node.set("mathvariant", "normal")   # TeX sets capital Greek upright (\Theta, \Delta)
        node.text = text
        if name == "mi" and len(text) == 1 and unicodedata.category(text) in ("Sm", "Ps", "Pe"):
            node.tag = "mo"                         # \succeq, \pm, \langle: operators, not identifiers
        if node.tag == "mo" and "minsize" in node.attrib:
            node.set("stretchy", "true")            # \big| \Big\| : sized even where | is not a fence
        elif node.tag == "mo" and text in FENCES and "stretchy" not in node.attrib:
            node.set("stretchy", "false")           # \lvert, \langle: TeX stretches only \left \right
        if node.tag == "mo" and text in ORDINARY_OPERATORS and "lspace" not in node.attrib:
            node.set("lspace", "0")                 # TeX sets | and / without space around them;
            node.set("rspace", "0")                 # MathML's dictionary spaces them as infix ops
    elif "mathvariant" in node.attrib and node.get("mathvariant") != "normal":
        raise MathConversionError(f"{where}: mathvariant on <{name}> is not supported by MathML Core")
    if name == "mover" and _local(node[1].tag) == "mo" and node[1].text in ACCENTS:
        if node[1].text in ACCENT_FIXES and (node.get("accent") == "true"
                                             or node[1].get("stretchy") == "false"):
            node[1].text = ACCENT_FIXES[node[1].text]   # \hat x, \tilde x (not \widehat)
            node[1].set("stretchy", "false")
        node.set("accent", "true")                  # \bar, \widehat, \overline: set close, as TeX
    if name in ("msub", "msup", "msubsup") and _local(node[0].tag) == "mo" and "minsize" in node[0].attrib:
        base = node[0]                              # \big\|^2: as a script's base a sized operator
        node.remove(base)                           # keeps its normal size in Chromium; alone in an
        wrapper = ET.Element("mrow")                # mrow it takes its minsize
        wrapper.append(base)
        node.insert(0, wrapper)
    if name in ("msub", "msubsup") and _local(node[0].tag) == "mo" and (
            node[0].get("movablelimits") == "true" or (node[0].text or "").strip() in LIMIT_OPERATORS):
        node.tag = "munder" if name == "msub" else "munderover"
        node[0].set("movablelimits", "true")        # under in display style, a subscript inline


def _unary_signs(root: ET.Element) -> None:
    """A sign after an operator, a relation, an opening fence or a comma is unary (TeX's rule)."""
    for row in root.iter():
        if row.tag not in ROWS:
            continue
        previous = None
        for child in row:
            if child.tag == "mo" and child.text in SIGNS and "form" not in child.attrib and (
                    previous is None or (previous.tag == "mo" and previous.text not in CLOSERS)):
                child.set("form", "prefix")         # -1, [-1, 1], a = -b: no space after the sign
            previous = child


def tex_to_mathml(tex: str, display: bool = False) -> str:
    """MathML Core markup (one ``<math>`` element) for the TeX formula ``tex``.

    Parameters
    ----------
    tex : str
        The formula without delimiters, e.g. ``r"\\frac{a}{b}"``.
    display : bool, default False
        ``True`` for a displayed (block) formula, ``False`` for an inline one.

    Returns
    -------
    str
        ``<math xmlns=... display=...><semantics>...<annotation encoding="application/x-tex">``.

    Raises
    ------
    MathConversionError
        If latex2mathml fails, or its result would not render as the formula means (see the
        module docstring); the message names the formula and the reason.
    """
    if not isinstance(tex, str) or not tex.strip():
        raise MathConversionError(f"tex: expected a non-empty TeX string, got {tex!r}")
    tex = tex.strip()
    try:
        root = ET.fromstring(convert(tex, display="block" if display else "inline"))
    except ET.ParseError as exc:
        reason = ("alignment '&' (aligned/array environments) is not supported; write the lines as "
                  "separate formulas" if re.search(r"(?<!\\)&", tex) else "malformed MathML")
        raise MathConversionError(f"formula {tex!r}: latex2mathml produced {reason} ({exc})") from exc
    except Exception as exc:   # latex2mathml's own error classes
        raise MathConversionError(f"formula {tex!r}: latex2mathml failed ({type(exc).__name__}: {exc})") \
            from exc
    _fix_and_check(root, tex)
    _unary_signs(root)
    root.attrib.pop("xmlns", None)
    body = list(root)
    for child in body:
        root.remove(child)
    semantics = ET.SubElement(root, "semantics")
    content = body[0] if len(body) == 1 else ET.Element("mrow")
    if len(body) != 1:
        content.extend(body)
    semantics.append(content)
    annotation = ET.SubElement(semantics, "annotation", encoding="application/x-tex")
    annotation.text = tex
    root.set("xmlns", MATHML_NS)
    return ET.tostring(root, encoding="unicode", short_empty_elements=True)


def _strip_delimiters(body: str, display: bool) -> str:
    opening, closing = (r"\[", r"\]") if display else (r"\(", r"\)")
    if body.startswith(opening) and body.endswith(closing):
        return body[len(opening):-len(closing)]
    if display and body.startswith(r"\begin{"):
        return body                      # arithmatex passes environments through undelimited
    raise MathConversionError(f"arithmatex output {body[:80]!r}: expected {opening}...{closing}")


def convert_html(html: str, where: str = "page") -> tuple[str, int]:
    """Every formula of a rendered page's ``html`` converted to MathML.

    Parameters
    ----------
    html : str
        The HTML of a page's content (what mkdocs passes to ``on_page_content``).
    where : str, default "page"
        The page's name, for the error message.

    Returns
    -------
    tuple of (str, int)
        The HTML with arithmatex spans/divs, ``:math:`` roles and ``.. math::`` blocks replaced by
        MathML, and the number of formulas converted.

    Raises
    ------
    MathConversionError
        Listing every formula of the page that could not be converted.
    """
    errors: list[str] = []
    count = 0

    def render(tex: str, display: bool) -> str:
        nonlocal count
        try:
            math = tex_to_mathml(tex, display)
        except MathConversionError as exc:
            errors.append(str(exc))
            return ""
        count += 1
        return math

    def arithmatex(match: re.Match) -> str:
        tag, body = match.group(1), unescape(match.group(2)).strip()
        display = tag == "div"
        try:
            tex = _strip_delimiters(body, display)
        except MathConversionError as exc:
            errors.append(str(exc))
            return match.group(0)
        return f'<{tag} class="arithmatex">{render(tex, display)}</{tag}>'

    html = ARITHMATEX.sub(arithmatex, html)
    html = RST_ROLE.sub(lambda m: f'<span class="arithmatex">{render(unescape(m.group(1)), False)}</span>',
                        html)
    html = RST_DIRECTIVE.sub(
        lambda m: f'<div class="arithmatex">{render(unescape(TAG.sub("", m.group(1))), True)}</div>', html)
    if "<p>.. math::</p>" in html:
        errors.append("a docstring's '.. math::' directive is not followed by an indented formula block")
    if errors:
        raise MathConversionError(f"{where}: {len(errors)} formula(s) cannot be rendered as MathML:\n  "
                                  + "\n  ".join(errors))
    return html, count


def _convert_toc(items, where: str) -> None:
    """Formulas in headings: the table of contents holds them as text ``\\(...\\)``."""
    for item in items:
        item.title = INLINE_TEX.sub(
            lambda m: f'<span class="arithmatex">{_toc_math(m.group(1), where)}</span>', item.title)
        _convert_toc(item.children, where)


def _toc_math(tex: str, where: str) -> str:
    try:
        return tex_to_mathml(unescape(tex), display=False)
    except MathConversionError as exc:
        raise MathConversionError(f"{where} (table of contents): {exc}") from exc


def on_page_content(html: str, page, config, files) -> str:
    """MkDocs event: convert the page's formulas (and those of its table of contents)."""
    where = page.file.src_uri
    html, _ = convert_html(html, where)
    _convert_toc(page.toc, where)
    return html
