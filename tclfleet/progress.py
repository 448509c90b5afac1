"""Progress bars on stderr, said once: tqdm when it is installed and wanted, else nothing.

``disable=None`` is tqdm's "only on a terminal": a run under CI, a pipe or a test prints no bar.
tqdm belongs to the ``[sim]`` and ``[dnn]`` extras; a command that can run without it (``fleet report``
on a plots-only install) just shows no bar.
"""

from __future__ import annotations

import sys
from typing import Any

__all__ = ["bar"]


class _NoBar:
    """What :func:`bar` returns when no bar is shown: the calls used here, doing nothing."""

    n = 0

    def update(self, k: int = 1) -> None:
        self.n += k

    def set_postfix_str(self, s: str = "", refresh: bool = True) -> None:
        pass

    def set_description_str(self, s: str = "", refresh: bool = True) -> None:
        pass

    def refresh(self) -> None:
        pass

    def close(self) -> None:
        pass

    def __enter__(self) -> _NoBar:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


def bar(total: float | None, desc: str, unit: str = "it", enabled: bool = True, **kw: Any) -> Any:
    """A tqdm bar on stderr (``disable=None``: shown on a terminal only), or a do-nothing stand-in
    when ``enabled`` is false or tqdm is not installed."""
    if not enabled:
        return _NoBar()
    try:
        from tqdm import tqdm
    except ModuleNotFoundError:
        return _NoBar()
    return tqdm(total=total, desc=desc, unit=unit, disable=None, file=sys.stderr, dynamic_ncols=True, **kw)
