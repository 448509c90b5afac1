"""Offline build of the firmware with Debian's avr-gcc + Arduino core (``firmware/Makefile``),
the host builds of the C++ core, and the simavr harness."""

from __future__ import annotations

import os
import re
import shutil
import subprocess
from pathlib import Path

from . import FIRMWARE_DIR

APT_PKGS = ("gcc-avr", "avr-libc", "binutils-avr", "arduino-core-avr", "simavr", "libsimavr-dev")
ARDUINO_CORE = Path("/usr/share/arduino/hardware/arduino/avr/cores/arduino")
SIMAVR_HEADER = Path("/usr/include/simavr/sim_avr.h")
SRAM_BYTES, FLASH_BYTES = 2048, 32768 - 512      # ATmega328P; optiboot takes 512 B


class ToolchainMissing(RuntimeError):
    pass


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
    subprocess.run(["make", "-C", str(FIRMWARE_DIR), "sysdeps"], check=True)


def ensure_toolchain(install: bool = False) -> None:
    miss = missing_tools()
    if miss and install:
        install_sysdeps()
        miss = missing_tools()
    if miss:
        raise ToolchainMissing("missing: " + ", ".join(miss) + f" (install: apt-get install {' '.join(APT_PKGS)}"
                               " or `make sysdeps`)")


def make(*targets: str, build_dir: str | Path | None = None, extra: dict[str, str] | None = None) -> Path:
    """Run ``make -C firmware <targets>``; returns the build directory."""
    bdir = Path(build_dir) if build_dir else FIRMWARE_DIR / "build"
    args = ["make", "-s", "-C", str(FIRMWARE_DIR), f"BUILD={bdir.resolve()}", f"-j{min(2, os.cpu_count() or 1)}"]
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
    bdir = (Path(build_dir) if build_dir else FIRMWARE_DIR / "build").resolve()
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
