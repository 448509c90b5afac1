"""PlatformIO without its registry: ``tclfleet firmware pio ARGS`` runs ``pio ARGS`` in the firmware
project (:func:`~.build.firmware_sources`) with a private core dir whose ``tool-scons`` package is
PyPI's scons==4.11.1, so the offline envs (``uno_offline``, ``native_offline`` — the local dev-platform in
firmware/pio/platform-offline) build and test with no network. The ``uno`` env stays the
ordinary one (platform = atmelavr) for users with network. Build output and the core dir live in
:func:`~.build.firmware_workdir` (the checkout's firmware/.pio, or a per-user cache for a wheel).
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

from .build import firmware_sources, firmware_workdir

TOOL_SCONS_VERSION = "4.41101.0"        # PlatformIO's encoding of SCons 4.11.1 (platformio/dependencies.py)

LAUNCHER = '''"""tool-scons launcher: SCons from the Python environment (PyPI scons==4.11.1)."""
import sys

import SCons.Script

if __name__ == "__main__":
    sys.exit(SCons.Script.main())
'''


class PioUnavailable(RuntimeError):
    pass


def pio_executable() -> str:
    exe = Path(sys.executable).with_name("pio")
    found = str(exe) if exe.exists() else shutil.which("pio") or shutil.which("platformio")
    if not found:
        raise PioUnavailable("PlatformIO is not installed: pip install '.[firmware]' in a tclfleet checkout")
    return found


def workspace_dir() -> Path:
    """PlatformIO's workspace (``.pio``: builds, libdeps) for the firmware project."""
    return firmware_workdir() / ".pio"


def pio_env(core_dir: Path | None = None) -> dict[str, str]:
    """The environment ``pio`` runs in: the workspace outside a packaged (read-only) project, telemetry off,
    and with ``core_dir`` the private core dir of the offline envs."""
    env = {**os.environ, "PLATFORMIO_WORKSPACE_DIR": str(workspace_dir()), "PLATFORMIO_SETTING_ENABLE_TELEMETRY": "no"}
    if core_dir is not None:
        env.update({"PLATFORMIO_CORE_DIR": str(core_dir), "PLATFORMIO_SETTING_CHECK_PLATFORMIO_INTERVAL": "3650",
                    "PLATFORMIO_SETTING_CHECK_PRUNE_SYSTEM_THRESHOLD": "0"})
    return env


def ensure_tool_scons(core_dir: Path | None = None) -> Path:
    """Install the tool-scons package (manifest, .piopm, launcher) into ``core_dir``."""
    try:
        import SCons  # noqa: F401
    except ImportError:
        raise PioUnavailable("SCons is not installed: pip install scons==4.11.1 (tclfleet[firmware])") from None
    pkg = (core_dir or workspace_dir() / "core-offline") / "packages" / "tool-scons"
    pkg.mkdir(parents=True, exist_ok=True)
    (pkg / "package.json").write_text(json.dumps({
        "name": "tool-scons", "version": TOOL_SCONS_VERSION, "description": "SCons 4.11.1 from PyPI (offline)",
        "keywords": ["build tool"], "license": "MIT", "system": "*"}))
    (pkg / ".piopm").write_text(json.dumps({
        "type": "tool", "name": "tool-scons", "version": TOOL_SCONS_VERSION,
        "spec": {"owner": "platformio", "id": None, "name": "tool-scons", "requirements": None, "uri": None}}))
    (pkg / "scons.py").write_text(LAUNCHER)
    return pkg


def run_pio(args: list[str], core_dir: Path | None = None, **kw) -> subprocess.CompletedProcess:
    """``pio ARGS`` in the firmware project with the offline core dir (default ``core-offline`` in the
    workspace); telemetry off."""
    exe = pio_executable()
    core_dir = core_dir or workspace_dir() / "core-offline"
    ensure_tool_scons(core_dir)
    return subprocess.run([exe, *args], cwd=firmware_sources(), env=pio_env(core_dir), **kw)
