"""Offline build of the firmware with Debian's avr-gcc + Arduino core (``firmware/Makefile``),
the host builds of the C++ core, and the simavr harness; where the firmware project is
(:func:`firmware_sources`) and where its builds go (:func:`firmware_workdir`)."""

from __future__ import annotations

import os
import re
import shutil
import subprocess
from importlib import resources
from pathlib import Path

from tclbase import __version__

from . import FIRMWARE_DIR, REPO_ROOT

APT_PKGS = ("gcc-avr", "avr-libc", "binutils-avr", "arduino-core-avr", "simavr", "libsimavr-dev")
ARDUINO_CORE = Path("/usr/share/arduino/hardware/arduino/avr/cores/arduino")
SIMAVR_HEADER = Path("/usr/include/simavr/sim_avr.h")
SRAM_BYTES, FLASH_BYTES = 2048, 32768 - 512      # ATmega328P; optiboot takes 512 B


class ToolchainMissing(RuntimeError):
    pass


class SourcesMissing(RuntimeError):
    """Neither the packaged firmware project nor this package's checkout is there (a broken install)."""


def _packaged_sources() -> Path:
    return Path(str(resources.files("tclfleet.firmware") / "sources"))


def _is_checkout() -> bool:
    """This package runs from the checkout that holds ``firmware/`` (an editable install or ``python -m``
    in the tree), not from an install whose parent folder merely has a ``firmware/``."""
    pyproject = REPO_ROOT / "pyproject.toml"
    return (FIRMWARE_DIR / "platformio.ini").is_file() and pyproject.is_file() \
        and 'name = "tclfleet"' in pyproject.read_text(encoding="utf-8")


def firmware_sources() -> Path:
    """The firmware project (platformio.ini, src/, lib/, test/, emu/, Makefile): the copy a wheel ships
    as ``tclfleet/firmware/sources`` (pyproject.toml maps firmware/ there), else the checkout's
    ``firmware/`` when this package runs from it — the same files, which a checkout keeps only once."""
    packaged = _packaged_sources()
    if (packaged / "platformio.ini").is_file():
        return packaged
    if _is_checkout():
        return FIRMWARE_DIR
    raise SourcesMissing(f"the firmware sources are missing: neither {packaged} (an installed wheel) nor "
                         f"{FIRMWARE_DIR} (a checkout) holds platformio.ini; reinstall tclfleet")


def firmware_workdir() -> Path:
    """Where builds of the firmware go (``build/`` of the Makefile, ``.pio/`` of PlatformIO): the
    checkout's ``firmware/`` itself (both are git-ignored there), or for an installed wheel a per-user
    cache folder, since site-packages may be read-only and is no place for build output."""
    if firmware_sources() == FIRMWARE_DIR:
        return FIRMWARE_DIR
    cache = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache")
    return cache / "tclfleet" / f"firmware-{__version__}"


def missing_tools() -> list[str]:
    """What is missing for the AVR build and the emulator (empty when all is there)."""
    out = [t for t in ("avr-gcc", "avr-g++", "avr-size", "avr-objcopy", "g++", "gcc", "make") if not shutil.which(t)]
    if not ARDUINO_CORE.is_dir():
        out.append(str(ARDUINO_CORE))
    if not SIMAVR_HEADER.is_file():
        out.append(str(SIMAVR_HEADER))
    return out


def install_sysdeps() -> None:
    """``make -C firmware sysdeps``: apt-get the Debian packages that are missing."""
    subprocess.run(["make", "-C", str(firmware_sources()), "sysdeps"], check=True)


def ensure_toolchain(install: bool = False) -> None:
    miss = missing_tools()
    if miss and install:
        install_sysdeps()
        miss = missing_tools()
    if miss:
        raise ToolchainMissing("missing: " + ", ".join(miss) + f" (install: apt-get install {' '.join(APT_PKGS)}"
                               " or `make sysdeps`)")


def make(*targets: str, build_dir: str | Path | None = None, extra: dict[str, str] | None = None) -> Path:
    """Run ``make -C firmware <targets>`` (the sources stay read-only: output goes to ``build_dir``,
    default ``build/`` of :func:`firmware_workdir`); returns the build directory."""
    bdir = Path(build_dir) if build_dir else firmware_workdir() / "build"
    bdir.mkdir(parents=True, exist_ok=True)
    args = ["make", "-s", "-C", str(firmware_sources()), f"BUILD={bdir.resolve()}", f"-j{min(2, os.cpu_count() or 1)}"]
    args += [f"{k}={v}" for k, v in (extra or {}).items()]
    r = subprocess.run(args + list(targets), capture_output=True, text=True)
    if r.returncode != 0:
        raise RuntimeError(f"firmware build failed ({' '.join(targets)}):\n{r.stdout}\n{r.stderr}")
    return bdir.resolve()


def build_firmware(build_dir: str | Path | None = None) -> Path:
    """Build firmware.elf/.hex; returns the ELF path."""
    ensure_toolchain()
    return make("all", build_dir=build_dir) / "firmware.elf"


def build_emulator(build_dir: str | Path | None = None) -> Path:
    ensure_toolchain()
    return make("emu", build_dir=build_dir) / "tclemu"


def build_host(target: str, build_dir: str | Path | None = None) -> Path:
    """A host binary: ``host/test_core_float``, ``host/golden_double``, ..."""
    bdir = (Path(build_dir) if build_dir else firmware_workdir() / "build").resolve()
    make(str(bdir / target), build_dir=bdir)
    return bdir / target


def memory_usage(elf: str | Path) -> dict:
    """Flash and static SRAM use from ``avr-size -A``: text+data (flash), data+bss (SRAM)."""
    out = subprocess.run(["avr-size", "-A", str(elf)], capture_output=True, text=True, check=True).stdout
    sec = {m.group(1): int(m.group(2)) for m in re.finditer(r"^\.(\w+)\s+(\d+)", out, re.M)}
    flash = sec.get("text", 0) + sec.get("data", 0)
    sram = sec.get("data", 0) + sec.get("bss", 0) + sec.get("noinit", 0)
    return {"flash_bytes": flash, "flash_frac": flash / FLASH_BYTES, "sram_static_bytes": sram,
            "sram_static_frac": sram / SRAM_BYTES, "sections": sec}
