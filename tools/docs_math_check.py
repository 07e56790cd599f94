"""Does the docs site show its formulas without a network? Build it, scan it, open it in Chromium.

The site's TeX is turned into MathML at build time (docs/hooks/tex_mathml.py), so a page needs
neither MathJax nor a CDN. This script checks that end to end::

    python tools/docs_math_check.py                 # build into a temp dir, check every page
    python tools/docs_math_check.py --site site     # check an existing build
    python tools/docs_math_check.py --screenshot out.png --pages concepts/kernels/index.html

1. ``mkdocs build --strict`` (unless ``--site``); a formula the hook cannot convert fails it.
2. Every HTML file: no ``<script src>`` from another host, no TeX delimiters ``\\(``/``\\[``, TeX
   commands, ``:math:`` roles or ``.. math::`` left in the text (code blocks excepted).
3. Every page with formulas, in headless Chromium with all host names unresolvable (no network):
   after load, each ``<math>`` has MathML layout (computed ``display`` ``inline math``/``block math``)
   and a non-empty box, each visible ``<mfrac>`` has its numerator above its denominator and each
   visible ``<msup>`` its script above the base's bottom (which plain inline text would not), and
   no TeX is left in the rendered text.

It prints ``name: value`` lines and exits with status 1 on the first failed check. The functions are
used by tests/test_docs_math.py.
"""
from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
from html import unescape
from html.parser import HTMLParser
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

# Headless, no sandbox (root in CI containers), and no network: every host name fails to resolve.
CHROMIUM_FLAGS = ("--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                  "--disable-background-networking", "--disable-component-update", "--disable-sync",
                  "--host-resolver-rules=MAP * ~NOTFOUND")
# Left-over TeX in visible text: delimiters, a command of two or more letters, the numpydoc roles.
RAW_TEX = re.compile(r"\\[()\[\]]|\\[A-Za-z]{2,}|:math:|\.\. math::")
SKIP_TEXT_IN = frozenset(("pre", "code", "script", "style", "annotation", "textarea", "kbd"))
MARKER = "kn-mathcheck"

# Runs in the page after it is parsed; writes its findings into <pre id=MARKER> for --dump-dom.
PROBE = """<script>(() => {
  const box = e => e.getBoundingClientRect();
  const shown = e => { const r = box(e); return r.width > 0 && r.height > 0; };
  const maths = [...document.querySelectorAll("math")];
  const tex = m => (m.querySelector("annotation") || m).textContent.slice(0, 120);
  const fracs = [...document.querySelectorAll("mfrac")].filter(shown);
  const sups = [...document.querySelectorAll("msup")].filter(shown);
  const raw = [];
  const walk = document.createTreeWalker(document.body, NodeFilter.SHOW_TEXT);
  const re = new RegExp(%s);
  for (let n = walk.nextNode(); n; n = walk.nextNode()) {
    const p = n.parentElement;
    if (p.closest("pre, code, script, style, annotation, textarea, kbd, #%s")) continue;
    if (re.test(n.data) && p.getClientRects().length) raw.push(n.data.trim().slice(0, 120));
  }
  const out = {
    math: maths.length,
    math_layout: maths.filter(m => /math/.test(getComputedStyle(m).display)).length,
    math_shown: maths.filter(shown).length,
    not_shown: maths.filter(m => !shown(m)).map(tex).slice(0, 10),
    not_laid_out: maths.filter(m => !/math/.test(getComputedStyle(m).display)).map(tex).slice(0, 10),
    mfrac: fracs.length,
    mfrac_stacked: fracs.filter(f => box(f.children[0]).bottom <= box(f.children[1]).top + 1).length,
    msup: sups.length,
    msup_raised: sups.filter(s => box(s.children[1]).bottom < box(s.children[0]).bottom - 0.5).length,
    raw_tex: raw.slice(0, 10),
  };
  const pre = document.createElement("pre");
  pre.id = "%s";
  pre.textContent = JSON.stringify(out);
  document.body.appendChild(pre);
})();</script>""" % (json.dumps(RAW_TEX.pattern), MARKER, MARKER)


class DocsMathError(AssertionError):
    """A check of the site's formulas failed (the message names the page and what was found)."""


# --------------------------------------------------------------------------- build
def build_site(site_dir: Path, timeout: float = 600.0) -> float:
    """Run ``mkdocs build --strict`` into ``site_dir``; return the wall time in seconds."""
    env = {**os.environ, "NO_MKDOCS_2_WARNING": "1"}   # silence Material's end-of-life banner
    start = time.perf_counter()
    proc = subprocess.run([sys.executable, "-m", "mkdocs", "build", "--strict", "--site-dir", str(site_dir)],
                          cwd=ROOT, capture_output=True, text=True, timeout=timeout, env=env)
    seconds = time.perf_counter() - start
    if proc.returncode != 0:
        raise DocsMathError(f"mkdocs build --strict failed (exit {proc.returncode}):\n{proc.stderr[-6000:]}")
    return seconds


# --------------------------------------------------------------------------- static scan
class _TextScanner(HTMLParser):
    """Remote script sources, ``<math>`` count and the text outside code, scripts and annotations."""

    def __init__(self) -> None:
        super().__init__(convert_charrefs=True)
        self.remote_scripts: list[str] = []
        self.math = 0
        self.text: list[str] = []
        self.roles_in_code: list[str] = []
        self._skip: list[str] = []

    def handle_starttag(self, tag, attrs):
        attrs = dict(attrs)
        if tag == "script" and re.match(r"(https?:)?//", attrs.get("src") or ""):
            self.remote_scripts.append(attrs["src"])
        if tag == "math":
            self.math += 1
        if tag in SKIP_TEXT_IN:
            self._skip.append(tag)

    def handle_endtag(self, tag):
        if self._skip and self._skip[-1] == tag:
            self._skip.pop()

    def handle_data(self, data):
        if not self._skip:
            self.text.append(data)
        elif self._skip == ["code"] and ":math:`" in data:
            self.roles_in_code.append(data.strip()[:120])    # inline code, e.g. a docstring's type


def scan_html(html: str) -> dict:
    """What one page's HTML holds: ``<math>`` count, remote script sources, left-over TeX.

    Returns
    -------
    dict
        ``math`` (int), ``remote_scripts`` (list of src), ``raw_tex`` (snippets of text, outside
        code blocks, that still hold TeX) and ``roles_in_code`` (inline code spans holding a
        ``:math:`` role, as a numpydoc type field written as a sentence renders).
    """
    scanner = _TextScanner()
    scanner.feed(html)
    scanner.close()
    text = "".join(scanner.text)
    raw = [text[max(0, m.start() - 40):m.end() + 40].replace("\n", " ") for m in RAW_TEX.finditer(text)]
    return {"math": scanner.math, "remote_scripts": scanner.remote_scripts, "raw_tex": raw,
            "roles_in_code": scanner.roles_in_code}


def scan_site(site: Path) -> dict[str, dict]:
    """:func:`scan_html` of every HTML file of the built site, by path relative to ``site``."""
    pages = sorted(site.rglob("*.html"))
    if not pages:
        raise DocsMathError(f"site: no HTML files under {site}; is it a built site?")
    return {p.relative_to(site).as_posix(): scan_html(p.read_text(encoding="utf-8")) for p in pages}


def check_scan(scan: dict[str, dict]) -> None:
    """Raise :class:`DocsMathError` listing pages with remote scripts or left-over TeX."""
    remote = {page: r["remote_scripts"] for page, r in scan.items() if r["remote_scripts"]}
    if remote:
        raise DocsMathError(f"scripts loaded from the network: {remote}")
    raw = {page: r["raw_tex"][:5] for page, r in scan.items() if r["raw_tex"]}
    if raw:
        raise DocsMathError(f"TeX left as text (not converted to MathML): {raw}")


def check_roles_in_code(scan: dict[str, dict]) -> None:
    """Raise :class:`DocsMathError` if an inline code span shows a ``:math:`` role verbatim."""
    found = {page: r["roles_in_code"] for page, r in scan.items() if r["roles_in_code"]}
    if found:
        raise DocsMathError(f":math: roles shown verbatim in inline code (in a docstring, a type field "
                            f"written as a sentence?): {found}")


# --------------------------------------------------------------------------- Chromium
def chromium_executable() -> str | None:
    """The Chromium (or Chrome) on PATH, or None."""
    for name in ("chromium", "chromium-browser", "google-chrome", "google-chrome-stable"):
        if shutil.which(name):
            return shutil.which(name)
    return None


def _chromium(args: list[str], timeout: float) -> subprocess.CompletedProcess:
    exe = chromium_executable()
    if exe is None:
        raise DocsMathError("chromium: not found on PATH (apt-get install chromium)")
    with tempfile.TemporaryDirectory(prefix="kn-chromium-") as profile:
        return subprocess.run([exe, *CHROMIUM_FLAGS, f"--user-data-dir={profile}", *args],
                              capture_output=True, text=True, timeout=timeout)


def render_page(page: Path, timeout: float = 120.0) -> dict:
    """What Chromium laid out for ``page`` (the probe's findings; see the module docstring).

    A copy of the page with the probe script is written next to it (so that its relative links
    resolve) and removed afterwards.
    """
    html = page.read_text(encoding="utf-8")
    if "</body>" not in html:
        raise DocsMathError(f"{page}: no </body> to attach the probe to")
    probe_page = page.with_name(f".{page.stem}.{MARKER}.html")
    tmp = probe_page.with_suffix(".tmp")
    tmp.write_text(html.replace("</body>", PROBE + "</body>", 1), encoding="utf-8")
    os.replace(tmp, probe_page)
    try:
        proc = _chromium(["--window-size=1280,2000", "--dump-dom", probe_page.resolve().as_uri()], timeout)
    finally:
        probe_page.unlink(missing_ok=True)
    found = re.search(rf'<pre id="{MARKER}">(.*?)</pre>', proc.stdout, re.S)
    if proc.returncode != 0 or found is None:
        raise DocsMathError(f"{page}: chromium --dump-dom gave no probe result (exit {proc.returncode}):\n"
                            f"{proc.stderr[-3000:]}")
    return json.loads(unescape(found.group(1)))


def check_render(page: str, result: dict, expected_math: int) -> None:
    """Raise :class:`DocsMathError` unless Chromium rendered all ``expected_math`` formulas of ``page``."""
    problems = []
    if result["math"] != expected_math:
        problems.append(f"{result['math']} <math> elements in the DOM, {expected_math} in the HTML file")
    if result["math_layout"] != result["math"]:
        problems.append(f"no MathML layout for {result['math'] - result['math_layout']}: "
                        f"{result['not_laid_out']}")
    if result["mfrac_stacked"] != result["mfrac"]:
        problems.append(f"{result['mfrac'] - result['mfrac_stacked']} of {result['mfrac']} fractions "
                        "not stacked")
    if result["msup_raised"] != result["msup"]:
        problems.append(f"{result['msup'] - result['msup_raised']} of {result['msup']} superscripts "
                        "not raised")
    if result["raw_tex"]:
        problems.append(f"TeX in the rendered text: {result['raw_tex']}")
    if problems:
        raise DocsMathError(f"{page} in Chromium: " + "; ".join(problems))


def screenshot(page: Path, out: Path, width: int = 1000, height: int = 1400, scale: float = 2.0,
               timeout: float = 120.0) -> Path:
    """A PNG of ``page`` as headless Chromium shows it offline."""
    out = Path(out).resolve()
    proc = _chromium([f"--window-size={width},{height}", f"--force-device-scale-factor={scale}",
                      f"--screenshot={out}", page.resolve().as_uri()], timeout)
    if proc.returncode != 0 or not out.is_file():
        raise DocsMathError(f"{page}: chromium --screenshot failed (exit {proc.returncode}):\n"
                            f"{proc.stderr[-3000:]}")
    return out


# --------------------------------------------------------------------------- command line
def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--site", type=Path,
                        help="an existing build to check (default: build into a temp dir)")
    parser.add_argument("--pages", nargs="*", help="pages to open in Chromium, relative to the site "
                        "(default: every page with formulas)")
    parser.add_argument("--screenshot", type=Path, help="write a PNG of the first page checked in Chromium")
    args = parser.parse_args(argv)
    failures: list[str] = []

    def run(name: str, step, *step_args) -> None:
        try:
            step(*step_args)
            print(f"{name}: ok")
        except DocsMathError as exc:
            print(f"{name}: FAILED", flush=True)
            failures.append(str(exc))

    with tempfile.TemporaryDirectory(prefix="kn-site-") as tmp:
        site = args.site
        try:
            if site is None:
                site = Path(tmp) / "site"
                print(f"build seconds: {build_site(site):.2f}")
            scan = scan_site(site)
        except DocsMathError as exc:
            print(f"FAILED: {exc}", file=sys.stderr)
            return 1
        with_math = [p for p, r in scan.items() if r["math"]]
        print(f"pages: {len(scan)}")
        print(f"pages with formulas: {len(with_math)}")
        print(f"formulas: {sum(r['math'] for r in scan.values())}")
        run("no remote scripts, no TeX left in the HTML", check_scan, scan)
        run("no :math: role shown as code", check_roles_in_code, scan)
        pages = args.pages or with_math
        unknown = [p for p in pages if p not in scan]
        if unknown:
            print(f"--pages: not pages of the site: {unknown}", file=sys.stderr)
            return 1
        if chromium_executable() is None:
            print("chromium: not installed, rendering not checked")
            pages = []
        for page in pages:
            try:
                result = render_page(site / page)
                check_render(page, result, scan[page]["math"])
                print(f"chromium {page}: {result['math']} formulas laid out, {result['mfrac']} fractions "
                      f"stacked, {result['msup']} superscripts raised, {result['math_shown']} shown")
            except DocsMathError as exc:
                print(f"chromium {page}: FAILED", flush=True)
                failures.append(str(exc))
        if args.screenshot and pages:
            print(f"screenshot: {screenshot(site / pages[0], args.screenshot)}")
    for failure in failures:
        print(f"FAILED: {failure}", file=sys.stderr)
    return 1 if failures else 0


if __name__ == "__main__":
    sys.exit(main())
