"""Run one GridLAB-D model through the PyPI ``gridlabd`` package (the peers benchmark's GridLAB-D).

    python run_gridlabd.py model.glm

Loads the GLM, initialises it, runs it to its stop time and finalises it (which flushes the
collector's file), as the package's README shows. Exit 1 with GridLAB-D's messages on failure.
"""

import sys

import gridlabd


def main() -> int:
    g = gridlabd.GridLabD()
    ok = g.load(sys.argv[1]) == 0 and g.setup_after_load() == 0 and g.run() == 0
    errors = [m for m in g.get_messages() if m.get("type") in ("ERROR", "FATAL")
              and "Property 'name' not found" not in m.get("message", "")]   # a harmless lookup by the wrapper
    g.finalize()
    for m in errors:
        print(f"{m['type']}: {m['message']}", file=sys.stderr)
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
