"""``tclfleet flash``, ``tclfleet firmware build|size|emulate`` and ``tclfleet bridge``."""

from __future__ import annotations

import argparse
import json
import sys
import time

from tclbase.cliutil import actions, command, deprecated_alias, emit, json_arg, usage_on
from tclbase.errors import UsageError


def register(sub: argparse._SubParsersAction) -> None:
    f = command(sub, "flash", _flash, "upload the firmware to an Arduino Uno (pio run -t upload)")
    f.add_argument("--serial-port", dest="port", help="serial port of the board (default: auto-detect)")
    deprecated_alias(f, "--port", "--serial-port")
    f.add_argument("--env", default="uno", help="PlatformIO environment (default: uno)")
    f.add_argument("--avrdude", action="store_true",
                   help="offline: build with Debian's avr-gcc (firmware/Makefile) and upload with avrdude")
    f.add_argument("--dry-run", action="store_true", help="print the upload command instead of running it")
    f.add_argument("--list", action="store_true", help="list the boards found and exit")
    json_arg(f)

    fsub = actions(sub, "firmware", "build the firmware offline, report its size, run it in the emulator",
                   "Offline firmware tools: the same sources `pio run -e uno` builds, compiled with Debian's "
                   "avr-gcc and Arduino core; the simavr emulator.", dest="fw_command")
    b = command(fsub, "build", _build, "build firmware/build/firmware.{elf,hex} and print flash/SRAM use")
    b.add_argument("--install", action="store_true", help="apt-get the toolchain if missing")
    json_arg(b)
    pi = command(fsub, "pio", _pio, "run PlatformIO offline in firmware/ (e.g. `run -e uno_offline`)")
    pi.add_argument("pio_args", nargs=argparse.REMAINDER, help="arguments for pio")
    e = command(fsub, "emulate", _emulate, "run the firmware in simavr with its UART on a TCP port")
    e.add_argument("--port", type=int, default=0, help="TCP port (default: any free port)")
    e.add_argument("--duration", dest="seconds", type=float, default=0,
                   help="stop after this many simulated seconds (default: never)")
    deprecated_alias(e, "--seconds", "--duration")
    e.add_argument("--pin-log", dest="log", metavar="FILE", help="pin log file")
    e.add_argument("--vcd", help="VCD trace file (GTKWave)")
    e.add_argument("--realtime", action="store_true", help="throttle to real time")

    br = command(sub, "bridge", _bridge, "bridge a board's agents into a Zenoh fleet over serial")
    br.add_argument("--serial-port", dest="port", required=True,
                    help="serial port of the board, a pyserial URL: /dev/ttyACM0, socket://127.0.0.1:PORT, ...")
    deprecated_alias(br, "--port", "--serial-port")
    br.add_argument("--baud", type=int, default=115200)
    br.add_argument("--check", action="store_true", help="connect, print the board's identity and counters, exit")
    br.add_argument("--fleet", default="default", help="fleet name (default: 'default')")
    br.add_argument("--prefix", default="uno", help="agent ids are <prefix>0..3 (default: uno)")
    br.add_argument("--neighbours", help="comma-separated fleet agents the board's agents gossip with")
    br.add_argument("--zenoh-config", metavar="FILE", help="Zenoh JSON5 config file")
    br.add_argument("--zenoh-mode", dest="mode", choices=["peer", "client"], help="Zenoh mode")
    br.add_argument("--connect", action="append", metavar="ENDPOINT", help="Zenoh endpoint to connect to")
    br.add_argument("--listen", action="append", metavar="ENDPOINT", help="Zenoh endpoint to listen on")
    br.add_argument("--command-key", metavar="FILE", help="key file of `tclfleet keys new` used to verify commands")
    br.add_argument("--state-dir", help="directory keeping the last accepted command/signal sequences across "
                                        "restarts (default with a key: $XDG_STATE_HOME/tclfleet/bridge-PREFIX, as root "
                                        "/var/lib/tclfleet/bridge-PREFIX)")
    br.add_argument("--speedup", type=float, default=1.0, help="fleet clock speed-up (default 1: LED-scale TCLs)")
    br.add_argument("--epoch", type=float, help="fleet clock zero, unix seconds (default: now)")
    br.add_argument("--telemetry-hz", type=float, default=2.0)
    br.add_argument("--initial-mode", choices=["free", "sync"], default="sync")
    br.add_argument("--duration", type=float, help="stop after this many seconds (default: until signalled)")
    br.add_argument("--status-every", type=float, default=0.0, help="print a JSON status line every N seconds")


def _flash(args: argparse.Namespace) -> int:
    """Build and upload the firmware (firmware/) to an Arduino Uno with PlatformIO (`pio run -e uno
    -t upload`), or offline with avrdude. The port is auto-detected; exit code 2 when no board is
    attached."""
    from .flash import BOARD_VIDS, FlashError, detect_boards, flash
    if args.list:
        boards = detect_boards()
        if not boards:
            raise UsageError("no board attached")
        emit(args, {"boards": [{"device": p.device, "board": BOARD_VIDS[p.vid], "description": p.description}
                               for p in boards]},
             "\n".join(f"{p.device}\t{BOARD_VIDS[p.vid]}\t{p.description}" for p in boards))
        return 0
    with usage_on(FlashError):
        rc = flash(args.port, args.env, args.avrdude, args.dry_run)
    emit(args, {"dry_run": args.dry_run, "exit_code": rc})
    return rc


def _build(args: argparse.Namespace) -> int:
    from .build import ToolchainMissing, build_firmware, ensure_toolchain, memory_usage
    with usage_on(ToolchainMissing):
        ensure_toolchain(install=args.install)
    elf = build_firmware()
    mem = memory_usage(elf)
    doc = {"elf": str(elf), "hex": str(elf.with_suffix(".hex")), **{k: v for k, v in mem.items() if k != "sections"}}
    emit(args, doc, json.dumps(doc, indent=1))   # JSON either way; --json also keeps stdout to it
    return 0


def _pio(args: argparse.Namespace) -> int:
    """Runs `pio ARGS` in firmware/ with a private core dir whose tool-scons is PyPI's scons==4.11.1,
    so the offline envs uno_offline and native_offline build and test without the PlatformIO
    registry."""
    from .pio import PioUnavailable, run_pio
    if not args.pio_args:
        raise UsageError("give pio arguments, e.g. `tclfleet firmware pio run -e uno_offline`")
    with usage_on(PioUnavailable):
        return run_pio(args.pio_args).returncode


def _emulate(args: argparse.Namespace) -> int:
    """Runs the firmware in simavr. Its UART is served on TCP (pyserial URL socket://127.0.0.1:PORT,
    usable with `tclfleet bridge --serial-port`); pin changes are logged with simulated timestamps."""
    from .build import ToolchainMissing
    from .emulator import Emulator
    with usage_on(ToolchainMissing):
        emu = Emulator(sim_seconds=args.seconds or None, vcd=args.vcd, realtime=args.realtime,
                       tcp_port=args.port)
    if args.log:
        from pathlib import Path
        emu.pin_log = Path(args.log)
    emu.start()
    print(f"board UART at {emu.url}", flush=True)
    try:
        while emu.alive():
            time.sleep(0.2)
    except KeyboardInterrupt:
        pass
    emu.stop()
    print(f"simulated {emu.end_ns / 1e9:.3f} s", file=sys.stderr)
    return 0


def _bridge(args: argparse.Namespace) -> int:
    """Serial bridge: each of the board's four agents becomes a fleet agent on Zenoh (liveliness,
    gossip, telemetry, signed commands — verified here, on the host, before anything reaches the
    board); every control tick runs on the board (TICK_ONE frames). Survives board resets and
    pulled cables (reconnects and re-configures the board)."""
    from .bridge import run_bridge
    return run_bridge(args)
