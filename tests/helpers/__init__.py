"""Helpers shared by the test folders (importable as ``helpers.*``: the root conftest puts ``tests/`` on the path)."""
