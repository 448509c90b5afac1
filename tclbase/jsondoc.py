"""JSON documents the project reads and writes (key files, model metadata, run results), said once:
the object a file must hold, a field that must take one of a few values, and numpy values written.

Every error is the caller's own exception class (a ``ValueError`` subclass such as
``KeyFileError``), its message naming the source and the field."""

from __future__ import annotations

import json
from collections.abc import Sequence
from typing import Any


def json_object(text: str | bytes, source: object, error: type[Exception], what: str) -> dict[str, Any]:
    """``text`` parsed as a JSON object; else ``error`` naming ``source`` and saying it is not ``what``."""
    try:
        doc = json.loads(text)
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise error(f"{source}: not a {what} (invalid JSON: {e})") from None
    if not isinstance(doc, dict):
        raise error(f"{source}: not a {what} (expected a JSON object)")
    return doc


def one_of(doc: dict[str, Any], name: str, allowed: Sequence[Any], source: object, error: type[Exception]) -> Any:
    """``doc[name]``, which must be one of ``allowed``; else ``error`` naming ``source``, the field and its value."""
    v = doc.get(name)
    if v not in allowed:
        expected = repr(allowed[0]) if len(allowed) == 1 else f"one of {list(allowed)}"
        raise error(f"{source}: field {name!r} = {v!r}: expected {expected}")
    return v


def numpy_default(o: Any) -> Any:
    """``json.dumps(default=...)`` for numpy scalars and arrays (numpy is imported only when one is met)."""
    import numpy as np

    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    raise TypeError(f"not JSON serialisable: {type(o)}")
