"""The AVR build: the same sources `pio run -e uno` compiles, built offline with Debian's
avr-gcc and Arduino core, within the Uno's budget; the core itself is Arduino-free."""

from __future__ import annotations

import re
import subprocess

from tclfleet.firmware import FIRMWARE_DIR, build


def test_firmware_builds_within_budget(firmware_elf):
    assert firmware_elf.is_file() and firmware_elf.with_suffix(".hex").is_file()
    mem = build.memory_usage(firmware_elf)
    assert mem["sram_static_frac"] <= 0.5, mem
    assert mem["flash_frac"] <= 0.5, mem
    hexlines = firmware_elf.with_suffix(".hex").read_text().splitlines()
    assert hexlines[-1] == ":00000001FF"


def test_core_is_arduino_free_and_builds_for_avr_and_host(toolchain, tmp_path):
    core = FIRMWARE_DIR / "lib" / "tclcore"
    for h in core.glob("*.h"):
        incs = re.findall(r'#include\s*[<"]([^>"]+)[>"]', h.read_text())
        assert set(incs) <= {"math.h", "stdint.h", "string.h", "tclcore.h", "tclproto.h"}, (h.name, incs)
    src = tmp_path / "core.cpp"
    src.write_text('#include "tclcore.h"\n#include "tclproto.h"\n'
                   "float probe(tcl::Params* p, tcl::State* s, tcl::Config* c, unsigned char* o) {\n"
                   "  tcl::da_tick(p, s, 4, 1.0f, 0.5f, *c, o);\n"
                   "  tclp::FrameReader r; r.push(o[0]); return s[0].T; }\n")
    for cxx, extra in (("avr-g++", ["-mmcu=atmega328p", "-Os"]), ("g++", ["-O2"])):
        r = subprocess.run([cxx, "-std=gnu++11", "-Wall", "-Wextra", "-Werror", "-c", *extra, f"-I{core}", str(src),
                            "-o", str(tmp_path / f"core_{cxx}.o")], capture_output=True, text=True)
        assert r.returncode == 0, r.stderr


def test_sizes_on_avr(toolchain):
    """AVR: int is 16 bits and double is float32 — the core's assumptions."""
    src = ("#include <stdint.h>\nstatic_assert(sizeof(int) == 2, \"int\");\n"
           "static_assert(sizeof(double) == 4, \"double\");\nstatic_assert(sizeof(float) == 4, \"float\");\n")
    r = subprocess.run(["avr-g++", "-std=gnu++11", "-mmcu=atmega328p", "-fsyntax-only", "-x", "c++", "-"],
                       input=src, capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
