"""report.html: the report.md of a fleet run as one self-contained page (tclfleet.fleet.htmlreport)."""

from __future__ import annotations

import base64
import re
import tomllib

from tclfleet.fleet.htmlreport import markdown_to_html
from tclfleet.fleet.report import write_report
from tclfleet.fleet.scenario import parse_fleet_scenario
from tclfleet.fleet.verdict import Verdict

# a 1×1 PNG
PNG = base64.b64decode("iVBORw0KGgoAAAANSUhEUgAAAAEAAAABCAYAAAAfFcSJAAAADUlEQVR42mNk+M9QDwADhgGAWjR9awAAAABJRU5ErkJggg==")


def external_refs(page: str) -> list[str]:
    return re.findall(r"""(?:src|href)\s*=\s*["']?((?:[a-z]+:)?//[^"'\s>]*)""", page, re.I)


def test_markdown_subset_is_rendered_escaped_and_self_contained(tmp_path):
    (tmp_path / "a.png").write_bytes(PNG)
    md = "\n".join([
        "# Run `x<y>` — PASS", "", "text with <script>alert(1)</script> & **bold**", "",
        "- item `a|b`", "- [local](report.md) and [out](https://example.org/x)", "",
        "| checker | verdict |", "|---|---|", "| <b>c</b> | **FAIL** |", "",
        "![plot](a.png)", "", "![gone](missing.png) ![far](http://example.org/p.png)", "",
        "```", "<raw> & code", "```"])
    seen = []
    page = markdown_to_html(md, tmp_path, on_image=seen.append)
    assert page.startswith("<!DOCTYPE html>") and page.rstrip().endswith("</html>")
    assert "<h1>Run <code>x&lt;y&gt;</code> — PASS</h1>" in page
    assert "<script>" not in page and "&lt;script&gt;alert(1)&lt;/script&gt; &amp; <strong>bold</strong>" in page
    assert "<li>item <code>a|b</code></li>" in page
    assert '<a href="report.md">local</a>' in page and "out (<code>https://example.org/x</code>)" in page
    assert "<th>checker</th>" in page and "<td>&lt;b&gt;c&lt;/b&gt;</td><td><strong>FAIL</strong></td>" in page
    assert f'src="data:image/png;base64,{base64.b64encode(PNG).decode()}"' in page
    assert "missing.png not embedded" in page and "http://example.org/p.png not embedded" in page
    assert "<pre><code>&lt;raw&gt; &amp; code</code></pre>" in page
    assert external_refs(page) == [] and "<link" not in page and "<script" not in page
    assert seen == ["a.png", "missing.png", "http://example.org/p.png"]


def test_write_report_writes_both_pages_and_embeds_the_dashboard(tmp_path):
    sc = parse_fleet_scenario(tomllib.loads('name = "t_html"\nduration_s = 5\n[fleet]\nn = 2\n'
                                            '[[phases]]\nt_s = 0\nmode = "desync"\n'))
    (tmp_path / "check_consensus.png").write_bytes(PNG)
    verdicts = [Verdict("consensus", True, "within 1e-6 <ok>", plot="check_consensus.png"),
                Verdict("liveness", False, "2 silences")]
    write_report(tmp_path, sc, verdicts, {"spawn_s": 1.0}, progress=False)
    md = (tmp_path / "report.md").read_text()
    assert "## Dashboard" not in md
    (tmp_path / "dashboard.png").write_bytes(PNG)
    write_report(tmp_path, sc, verdicts, {"spawn_s": 1.0}, progress=False)
    md, page = (tmp_path / "report.md").read_text(), (tmp_path / "report.html").read_text()
    assert "## Dashboard\n\n![dashboard](dashboard.png)" in md
    assert "<h1>Fleet run <code>t_html</code> — FAIL</h1>" in page
    assert "<td>consensus</td><td>pass</td><td>within 1e-6 &lt;ok&gt;</td>" in page
    assert "<td>liveness</td><td><strong>FAIL</strong></td>" in page
    dash = page.index("<h2>Dashboard</h2>")
    assert page.index('<img alt="dashboard" src="data:image/png;base64,', dash) > dash
    srcs = re.findall(r'<img[^>]*src="([^"]*)"', page)
    assert len(srcs) == 2 and all(s.startswith("data:image/png;base64,") for s in srcs)
    assert external_refs(page) == []
