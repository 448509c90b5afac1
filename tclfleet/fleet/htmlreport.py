"""``report.html``: the run folder's ``report.md`` as one self-contained page.

Rendered from the Markdown itself (one source, two pages that cannot disagree) by a renderer of
exactly the subset the fleet report writes: ATX headings, paragraphs, ``-`` lists, pipe tables,
fenced code, images, links, inline code and ``**bold**``. Everything is HTML-escaped; PNG, JPEG,
GIF and SVG images in the run folder are embedded as base64 ``data:`` URIs and the CSS is inline,
so the page needs no network, no script and no other file. A link to an external URL stays text
(its address shown, no ``href``), as does an image that is not a local file.
"""

from __future__ import annotations

import base64
import html
import re
from collections.abc import Callable
from pathlib import Path

__all__ = ["markdown_to_html"]

_MIME = {".png": "image/png", ".jpg": "image/jpeg", ".jpeg": "image/jpeg", ".gif": "image/gif",
         ".svg": "image/svg+xml"}
_IMAGE = re.compile(r"!\[([^\]]*)\]\(([^)\s]+)\)")
_LINK = re.compile(r"\[([^\]]+)\]\(([^)\s]+)\)")
_BOLD = re.compile(r"\*\*(.+?)\*\*")
_HEADING = re.compile(r"(#{1,6})\s+(.*)")
_EXTERNAL = re.compile(r"(?i)^[a-z][a-z0-9+.-]*:")   # any scheme (http:, https:, file:, data:, javascript:)

CSS = """
body { font: 15px/1.45 -apple-system, "Segoe UI", Roboto, Helvetica, Arial, sans-serif; color: #1b1f24;
       max-width: 1100px; margin: 2em auto; padding: 0 1.2em; }
h1 { font-size: 1.6em; border-bottom: 2px solid #d0d7de; padding-bottom: .25em; }
h2 { font-size: 1.3em; margin-top: 1.6em; border-bottom: 1px solid #d0d7de; }
table { border-collapse: collapse; margin: .8em 0; }
th, td { border: 1px solid #d0d7de; padding: .3em .6em; vertical-align: top; text-align: left; }
th { background: #f6f8fa; }
tr:nth-child(even) td { background: #fbfcfd; }
code { font: .9em ui-monospace, SFMono-Regular, Menlo, Consolas, monospace; background: #f3f4f6;
       padding: .05em .3em; border-radius: 3px; }
pre { background: #f6f8fa; padding: .8em; overflow-x: auto; border-radius: 4px; }
pre code { background: none; padding: 0; }
img { max-width: 100%; height: auto; border: 1px solid #e5e7eb; }
strong.fail, td strong { color: #b42318; }
.missing { color: #8a6d3b; font-style: italic; }
"""


def _data_uri(folder: Path, src: str) -> str | None:
    """``data:`` URI of a local image inside ``folder`` (None if absent, not an image or outside)."""
    if _EXTERNAL.match(src) or src.startswith(("/", "\\")) or ".." in Path(src).parts:
        return None
    p = folder / src
    mime = _MIME.get(p.suffix.lower())
    if mime is None or not p.is_file():
        return None
    return f"data:{mime};base64,{base64.b64encode(p.read_bytes()).decode('ascii')}"


class _Inline:
    def __init__(self, folder: Path, on_image: Callable[[str], None] | None) -> None:
        self.folder, self.on_image = folder, on_image

    def image(self, alt: str, src: str) -> str:
        """``alt``/``src`` are still escaped text (HTML-safe); the file name is looked up unescaped."""
        uri = _data_uri(self.folder, html.unescape(src))
        if self.on_image is not None:
            self.on_image(html.unescape(src))
        if uri is None:
            return f'<span class="missing">[image {alt or src}: {src} not embedded]</span>'
        return f'<img alt="{alt}" src="{uri}">'

    def link(self, text: str, href: str) -> str:
        raw = html.unescape(href)
        if _EXTERNAL.match(raw) or raw.startswith("//"):
            return f"{text} (<code>{href}</code>)"   # self-contained: no way out of the page
        return f'<a href="{href}">{text}</a>'

    def __call__(self, text: str) -> str:
        parts = text.split("`")
        out = []
        for i, part in enumerate(parts):
            if i % 2 == 1 and i < len(parts) - 1:        # between a pair of backticks: code, verbatim
                out.append(f"<code>{html.escape(part)}</code>")
                continue
            if i % 2 == 1:                               # an unpaired backtick stays a backtick
                part = "`" + part
            s = html.escape(part, quote=True)
            s = _IMAGE.sub(lambda m: self.image(m.group(1), m.group(2)), s)
            s = _LINK.sub(lambda m: self.link(m.group(1), m.group(2)), s)
            s = _BOLD.sub(r"<strong>\1</strong>", s)
            out.append(s)
        return "".join(out)


def _cells(line: str) -> list[str]:
    body = line.strip()
    body = body[1:] if body.startswith("|") else body
    body = body[:-1] if body.endswith("|") and not body.endswith(r"\|") else body
    return [c.strip().replace(r"\|", "|") for c in re.split(r"(?<!\\)\|", body)]


def markdown_to_html(md: str, folder: str | Path, title: str | None = None,
                     on_image: Callable[[str], None] | None = None) -> str:
    """A self-contained HTML page of ``md`` (the subset of the module docstring).

    Parameters
    ----------
    md : str
        The Markdown text.
    folder : path
        Where relative image paths are found (the run folder).
    title : str, optional
        The page title (default: the first heading's text).
    on_image : callable, optional
        Called with each image's path as it is embedded (progress).

    Returns
    -------
    str
        The whole document, ``<!DOCTYPE html>`` to ``</html>``.
    """
    inline = _Inline(Path(folder), on_image)
    lines = md.splitlines()
    out: list[str] = []
    para: list[str] = []
    first_heading = None

    def flush() -> None:
        if para:
            out.append("<p>" + inline(" ".join(para)) + "</p>")
            para.clear()

    i = 0
    while i < len(lines):
        line = lines[i]
        s = line.strip()
        if s.startswith("```"):
            flush()
            j = i + 1
            while j < len(lines) and not lines[j].strip().startswith("```"):
                j += 1
            out.append("<pre><code>" + html.escape("\n".join(lines[i + 1:j])) + "</code></pre>")
            i = j + 1
            continue
        if not s:
            flush()
        elif m := _HEADING.fullmatch(s):
            flush()
            n = len(m.group(1))
            first_heading = first_heading or m.group(2)
            out.append(f"<h{n}>{inline(m.group(2))}</h{n}>")
        elif s.startswith("|"):
            flush()
            rows = []
            while i < len(lines) and lines[i].strip().startswith("|"):
                rows.append(_cells(lines[i]))
                i += 1
            head, body = rows[0], rows[1:]
            if body and all(re.fullmatch(r":?-{1,}:?", c) for c in body[0] if c):
                body = body[1:]
            t = ["<table>", "<thead><tr>" + "".join(f"<th>{inline(c)}</th>" for c in head) + "</tr></thead>", "<tbody>"]
            t += ["<tr>" + "".join(f"<td>{inline(c)}</td>" for c in r) + "</tr>" for r in body]
            out.append("\n".join(t + ["</tbody>", "</table>"]))
            continue
        elif s.startswith(("- ", "* ")):
            flush()
            items = []
            while i < len(lines) and lines[i].strip().startswith(("- ", "* ")):
                items.append(lines[i].strip()[2:])
                i += 1
            out.append("<ul>\n" + "\n".join(f"<li>{inline(x)}</li>" for x in items) + "\n</ul>")
            continue
        elif _IMAGE.fullmatch(s):
            flush()
            out.append(f"<figure>{inline(s)}</figure>")
        else:
            para.append(s)
        i += 1
    flush()
    head_title = html.escape(title or (first_heading or "report").replace("`", ""))
    return ("<!DOCTYPE html>\n<html lang=\"en\">\n<head>\n<meta charset=\"utf-8\">\n"
            f"<meta name=\"viewport\" content=\"width=device-width, initial-scale=1\">\n<title>{head_title}</title>\n"
            f"<style>{CSS}</style>\n</head>\n<body>\n" + "\n".join(out) + "\n</body>\n</html>\n")
