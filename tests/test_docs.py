"""The README and the docs site: the site builds strictly, every relative link and anchor resolves, the
figure tables match benchmarks/results/, and the README stays a five-minute read that opens with its two
commands."""

from __future__ import annotations

import importlib.util
import os
import re
import subprocess
import sys
import unicodedata
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
DOCS = ROOT / "docs"
PAGES = [README, *sorted(DOCS.glob("*.md"))]

_spec = importlib.util.spec_from_file_location("gen_tables", DOCS / "gen_tables.py")
gen_tables = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(gen_tables)

_FENCE = re.compile(r"^(```|~~~).*?^\1", re.S | re.M)
_CODE = re.compile(r"`[^`\n]*`")
_LINK = re.compile(r"(?<!!)\[[^\]\n]*\]\(([^)\s]+)\)")
_HEADING = re.compile(r"^#{1,6}\s+(.+?)\s*#*\s*$", re.M)


def _prose(text: str) -> str:
    """The text without code blocks and code spans, where a bracket is not a link."""
    return _CODE.sub("", _FENCE.sub("", text))


def _slugify(value: str, separator: str = "-") -> str:
    """Python-Markdown's toc slug (mkdocs' default): ASCII, word characters, lower case."""
    value = unicodedata.normalize("NFKD", value).encode("ascii", "ignore").decode("ascii")
    value = re.sub(r"[^\w\s-]", "", value).strip().lower()
    return re.sub(rf"[{separator}\s]+", separator, value)


def _unique(slug: str, seen: set[str]) -> str:
    """The toc extension's rule for a repeated heading: ``_1``, ``_2``, ... appended."""
    while slug in seen or not slug:
        m = re.match(r"^(.*)_([0-9]+)$", slug)
        slug = f"{m.group(1)}_{int(m.group(2)) + 1}" if m else f"{slug}_1"
    seen.add(slug)
    return slug


def _anchors(path: Path) -> set[str]:
    """The heading ids Python-Markdown's toc extension gives the page (what mkdocs links to)."""
    seen: set[str] = set()
    out = set()
    for title in _HEADING.findall(_FENCE.sub("", path.read_text())):
        plain = re.sub(r"`([^`]*)`", r"\1", title)
        plain = re.sub(r"\[([^\]]*)\]\([^)]*\)", r"\1", plain)
        plain = re.sub(r"[*_]", "", plain)
        out.add(_unique(_slugify(plain), seen))
    return out


def _links(path: Path) -> list[str]:
    return [t for t in _LINK.findall(_prose(path.read_text())) if not re.match(r"[a-z][a-z0-9+.-]*:", t)]


def test_the_markdown_pages_exist():
    assert README.exists() and (DOCS / "index.md").exists() and (ROOT / "mkdocs.yml").exists()
    assert len(PAGES) > 10


@pytest.mark.parametrize("page", PAGES, ids=lambda p: str(p.relative_to(ROOT)))
def test_every_relative_link_and_anchor_resolves(page):
    bad = []
    for target in _links(page):
        file_part, _, anchor = target.partition("#")
        dest = (page.parent / file_part).resolve() if file_part else page
        if not dest.exists():
            bad.append(f"{target}: no such file")
            continue
        if anchor and dest.suffix == ".md" and anchor not in _anchors(dest):
            bad.append(f"{target}: no heading with id {anchor!r} in {dest.relative_to(ROOT)}")
    assert not bad, f"{page.relative_to(ROOT)}: " + "; ".join(bad)


def test_the_slugs_are_python_markdowns():
    toc = pytest.importorskip("markdown.extensions.toc", reason="Python-Markdown comes with mkdocs (the test extra)")
    for title in ("2,000 agent processes", "Scenario file reference (tclfleet simulate)", "Exit codes",
                  "OpenADR 2.0b: a utility's events", "Concepts: the law in one page", "Peers — numpy, GridLAB-D"):
        assert _slugify(title) == toc.slugify(title, "-"), title


_TOP = ("tclbase", "edge_agent", "coordinator", "tclfleet", "firmware", "deploy", "tests", "benchmarks", "docs")
_PATH = re.compile(r"`((?:" + "|".join(_TOP) + r")/[^`\s]*)`")
# paths the docs name inside the installed wheel, not in the checkout
_WHEEL_ONLY = {"tclfleet/firmware/sources"}


def _repo_paths(text: str) -> list[str]:
    """The repository paths a page names in code spans (``tclfleet/sim/kernels.py``, ``tests/x.py::test``)."""
    out = []
    for raw in _PATH.findall(_FENCE.sub("", text)):
        path = raw.split("::", 1)[0].rstrip("/.,;:")
        if not any(c in path for c in "<>*…{}$") and path not in _WHEEL_ONLY:
            out.append(path)
    return out


@pytest.mark.parametrize("page", PAGES, ids=lambda p: str(p.relative_to(ROOT)))
def test_every_file_a_page_names_exists(page):
    """Modules move: a page that still names the old path fails here, not in a reader's shell."""
    missing = sorted({p for p in _repo_paths(page.read_text()) if not (ROOT / p).exists()})
    assert not missing, f"{page.relative_to(ROOT)} names files that do not exist: {missing}"


def test_the_link_checker_catches_a_broken_anchor(tmp_path):
    (tmp_path / "a.md").write_text("# Title\n\n## A `code` heading\n\nsee [b](#a-code-heading), [x](#nope)\n")
    anchors = _anchors(tmp_path / "a.md")
    assert "a-code-heading" in anchors and "title" in anchors and "nope" not in anchors
    assert _links(tmp_path / "a.md") == ["#a-code-heading", "#nope"]
    assert _repo_paths("`tclfleet/sim/kernels.py`, `tests/test_x.py::test_y`, `tclfleet/<fleet>/cmd`") == [
        "tclfleet/sim/kernels.py", "tests/test_x.py"]


def test_the_figure_tables_are_fresh():
    assert gen_tables.stale() == [], "run: python docs/gen_tables.py"
    r = subprocess.run([sys.executable, str(DOCS / "gen_tables.py"), "--check"], capture_output=True, text=True,
                       timeout=120)
    assert r.returncode == 0, r.stderr


def test_every_figure_block_names_a_known_table_and_every_table_is_shown():
    used = {name for page in PAGES for name in gen_tables.blocks(page.read_text())}
    assert used <= set(gen_tables.TABLES), used - set(gen_tables.TABLES)
    assert set(gen_tables.TABLES) <= used, f"tables no page shows: {set(gen_tables.TABLES) - used}"
    for name in used:
        assert "From `benchmarks/results/" in gen_tables.render_table(name)


def test_a_stale_figure_table_is_found(tmp_path):
    results = tmp_path / "benchmarks" / "results"
    results.mkdir(parents=True)
    (tmp_path / "docs").mkdir()
    for f in (ROOT / "benchmarks" / "results").glob("*.json"):
        (results / f.name).write_text(f.read_text())
    page = tmp_path / "docs" / "page.md"
    page.write_text("<!-- figures: dashboard.json#rows -->\nold\n<!-- /figures -->\n")
    (tmp_path / "README.md").write_text("# x\n")
    assert gen_tables.stale(tmp_path) == ["docs/page.md"]
    page.write_text(gen_tables.render(page.read_text(), results))
    assert gen_tables.stale(tmp_path) == []


def test_the_schema_tables_are_fresh_and_scanned_in_the_docs():
    from tclbase.schema import docs

    assert "docs/schema.md" in docs.DOCS
    assert "<!-- schema: " in (DOCS / "schema.md").read_text()
    assert docs.stale() == []


def test_the_readme_is_short_and_opens_with_the_two_commands():
    text = README.read_text()
    assert len(text.splitlines()) <= 200
    first = re.search(r"```sh\n(.*?)```", text, re.S)
    assert first and text.index("```sh") < text.index("\n## "), "the first block comes before any section"
    assert text.split("```sh", 1)[0].strip() == "# tclfleet"
    commands = [line.split("#", 1)[0].strip() for line in first.group(1).strip().splitlines()]
    assert commands == ["make demo", "make test"]
    assert "min" in first.group(1)


def test_the_site_builds_strictly(tmp_path):
    if importlib.util.find_spec("mkdocs") is None or importlib.util.find_spec("material") is None:
        pytest.skip("mkdocs-material is not installed (it is in the test extra: pip install -e '.[test]')")
    env = {**os.environ, "NO_MKDOCS_2_WARNING": "1"}
    r = subprocess.run([sys.executable, "-m", "mkdocs", "build", "--strict", "-q", "-d", str(tmp_path / "site")],
                       cwd=ROOT, capture_output=True, text=True, timeout=300, env=env)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    assert (tmp_path / "site" / "index.html").exists()
    assert (tmp_path / "site" / "benchmarks" / "index.html").exists()
    assert not (tmp_path / "site" / "gen_tables.py").exists()


def test_the_citation_and_changelog_are_there():
    yaml = pytest.importorskip("yaml", reason="PyYAML comes with mkdocs (the test extra)")

    cff = yaml.safe_load((ROOT / "CITATION.cff").read_text())
    assert cff["cff-version"] == "1.2.0" and cff["type"] == "software" and cff["title"] == "tclfleet"
    paper = cff["preferred-citation"]
    assert paper["title"].startswith("Thermostatic control for demand response")
    assert [a["family-names"] for a in paper["authors"]] == ["Singh", "Bajaria"]
    log = (ROOT / "CHANGELOG.md").read_text()
    assert "## [Unreleased]" in log and "tclbase" in log
