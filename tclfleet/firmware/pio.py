"""PlatformIO without its registry: ``tclfleet firmware pio ARGS`` runs ``pio ARGS`` in
firmware/ with a private core dir whose ``tool-scons`` package is PyPI's scons==4.11.1, so the
offline envs (``uno_offline``, ``native_offline`` — the local dev-platform in
firmware/pio/platform-offline) build and test with no network. The ``uno`` env stays the
ordinary one (platform = atmelavr) for users with network.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

from . import FIRMWARE_DIR

TOOL_SCONS_VERSION = "4.41101.0"        # PlatformIO's encoding of SCons 4.11.1 (platformio/dependencies.py)
CORE_DIR = FIRMWARE_DIR / ".pio" / "core-offline"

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


def ensure_tool_scons(core_dir: Path = CORE_DIR) -> Path:
    """Install the tool-scons package (manifest, .piopm, launcher) into ``core_dir``."""
    try:
        import SCons  # noqa: F401
    except ImportError:
        raise PioUnavailable("SCons is not installed: pip install scons==4.11.1 (tclfleet[firmware])") from None
    pkg = core_dir / "packages" / "tool-scons"
    pkg.mkdir(parents=True, exist_ok=True)
    (pkg / "package.json").write_text(json.dumps({
        "name": "tool-scons", "version": TOOL_SCONS_VERSION, "description": "SCons 4.11.1 from PyPI (offline)",
        "keywords": ["build tool"], "license": "MIT", "system": "*"}))
    (pkg / ".piopm").write_text(json.dumps({
        "type": "tool", "name": "tool-scons", "version": TOOL_SCONS_VERSION,
        "spec": {"owner": "platformio", "id": None, "name": "tool-scons", "requirements": None, "uri": None}}))
    (pkg / "scons.py").write_text(LAUNCHER)
    return pkg


def run_pio(args: list[str], core_dir: Path = CORE_DIR, **kw) -> subprocess.CompletedProcess:
    """``pio ARGS`` in firmware/ with the offline core dir; telemetry off."""
    exe = pio_executable()
    ensure_tool_scons(core_dir)
    env = {**os.environ, "PLATFORMIO_CORE_DIR": str(core_dir), "PLATFORMIO_SETTING_ENABLE_TELEMETRY": "no",
           "PLATFORMIO_SETTING_CHECK_PLATFORMIO_INTERVAL": "3650", "PLATFORMIO_SETTING_CHECK_PRUNE_SYSTEM_THRESHOLD": "0"}
    return subprocess.run([exe, *args], cwd=FIRMWARE_DIR, env=env, **kw)
