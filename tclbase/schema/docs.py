"""The docs' tables, generated from the declarations: every block of a Markdown file between
``<!-- schema: <module>.<Class> -->`` and ``<!-- /schema -->`` is the field table of that Struct.

    python -m tclbase.schema.docs            # rewrite the blocks of the project's docs
    python -m tclbase.schema.docs --check    # exit 1 if a block is stale (tests/test_schema.py)
"""

from __future__ import annotations

import argparse
import importlib
import re
import sys
from collections.abc import Callable
from pathlib import Path

from .core import fields_table

ROOT = Path(__file__).resolve().parents[2]
DOCS = ("edge_agent/PROTOCOL.md", "edge_agent/examples/README.md", "tclfleet/scenarios/README.md", "README.md",
        "deploy/README.md", "docs/schema.md")
_BLOCK = re.compile(r"(<!-- schema: (?P<name>[\w.]+) -->\n)(?P<body>.*?)(<!-- /schema -->)", re.S)


def table(dotted: str) -> str:
    """The Markdown table of the Struct ``dotted`` (``tclbase.schema.frames.Gossip`` or short
    ``frames.Gossip``)."""
    mod, _, cls = dotted.rpartition(".")
    if not mod.startswith("tclbase."):
        mod = f"tclbase.schema.{mod}"
    type_ = getattr(importlib.import_module(mod), cls)
    rows = ["| field | type | limits | default | meaning |", "|---|---|---|---|---|"]
    for name, typ, limits, default, meaning in fields_table(type_):
        cells = [f"`{name}`", typ, limits, default, meaning]
        rows.append("| " + " | ".join(c.replace("|", r"\|") for c in cells) + " |")
    return "\n".join(rows) + "\n"


def render(text: str) -> str:
    return _BLOCK.sub(lambda m: m.group(1) + table(m.group("name")) + m.group(4), text)


def stale(root: Path = ROOT) -> list[str]:
    """The doc files whose generated blocks differ from the declarations."""
    out = []
    for rel in DOCS:
        p = root / rel
        if p.exists() and render(p.read_text()) != p.read_text():
            out.append(rel)
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m tclbase.schema.docs", description=__doc__.split("\n\n")[0])
    ap.add_argument("--check", action="store_true", help="only report stale blocks (exit 1 if any)")
    args = ap.parse_args(argv)
    return refresh(stale(), render, ROOT, args.check, "schema tables", "python -m tclbase.schema.docs")


def refresh(bad: list[str], render: Callable[[str], str], root: Path, check: bool, what: str, command: str) -> int:
    """Rewrite the generated blocks of the doc files ``bad`` (relative to ``root``) with ``render``;
    with ``check`` only say which are stale (exit code 1 if any). Shared by every generator of doc
    blocks (these schema tables, ``docs/gen_tables.py``'s figure tables)."""
    if check:
        for rel in bad:
            print(f"{rel}: {what} are stale: run {command}", file=sys.stderr)
        return 1 if bad else 0
    for rel in bad:
        p = root / rel
        p.write_text(render(p.read_text()))
        print(f"rewrote {rel}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
