"""Decode + validate throughput of the wire frames: the schema layer (msgspec declarations in
``tclfleet/schema``) against the hand-written validators it replaced, in the same process.

    .venv/bin/python benchmarks/bench_schema.py [--seconds 1.0] [--before 12d2f04]

"Before" is ``edge_agent/wire.py`` as it was at commit ``--before`` (the last commit with the
hand-written decoders, with its hand-tuned gossip fast path), read from git and loaded as a module
beside the current one; "after" is today's ``edge_agent.wire``. Each frame mix is decoded for
``--seconds`` by each, alternating five rounds (best round kept), and both must agree on every
frame: the same accepted values, a drop for the same frames. Frame mixes:

* ``gossip`` — valid ratio-consensus gossip (the receive path's hot spot);
* ``gossip_totals`` — gossip carrying the 23 regulation totals;
* ``telemetry`` — valid telemetry (coordinator and harness intake);
* ``hello`` — a hello with 8 neighbours;
* ``junk`` — invalid gossip (bad types, out-of-range, non-finite, unknown keys, truncated);
* ``cmd_payload`` — the payload of a coordinator command with 300 slots, decoded and checked
  once its signature verified (before: msgpack with ``auth.py``'s limits, then its
  ``validate_body``, at ``--before``; after: ``edge_agent.envelope.open_payload``).

Results print and go to ``benchmarks/results/schema.json`` (frames/s before and after, and the
ratio after/before; > 1 means the schema layer is faster).
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import math
import platform
import subprocess
import sys
import time
from pathlib import Path

import msgpack

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
RESULTS = ROOT / "benchmarks" / "results"


def load_before(commit: str, path: str = "edge_agent/wire.py"):
    """``path`` at ``commit``, as a module beside the current ones (``edge_agent._<name>_before``)."""
    src = subprocess.run(["git", "-C", str(ROOT), "show", f"{commit}:{path}"], check=True,
                         capture_output=True, text=True).stdout
    spec = importlib.util.spec_from_loader(f"edge_agent._{Path(path).stem}_before", loader=None)
    mod = importlib.util.module_from_spec(spec)
    mod.__package__ = "edge_agent"          # its relative imports (.keys) resolve inside edge_agent
    sys.modules[spec.name] = mod            # (dataclasses look their module up there)
    exec(compile(src, f"{commit}:{path}", "exec"), mod.__dict__)
    return mod


def telemetry(wire, i: int) -> bytes:
    return wire.encode_telemetry({
        "src": f"agent-{i:05d}", "ts": 1.7e9 + i, "t": 1234.5, "s": i % 2, "T": 26.5, "f": 0.0031, "fnat": 0.003,
        "P": 1.66 * (i % 2), "mode": "desync", "alpha": 0.7, "slot": i, "guard": 0, "ovr": 0,
        "cons": {"y": 1.2, "z": 400.0, "r": 3, "D": 4, "est": 0.0031},
        "cnt": {"rx_gossip": 1000 + i, "gossip_accepted": 990, "drop_malformed": 3, "tx_gossip": 1001},
        "duty": 0.45, "dnat": 0.452, "Prated": 1.66, "lock": 0, "offer": [0.1, 0.2], "E": 12.5})


def frame_mixes(wire) -> dict[str, list[bytes]]:
    g = [wire.encode_gossip(f"agent-{i:05d}", 7, 1000 + i, 0, 0.5 + i * 1e-3, 160.0 + i, 1.7e9 + i)
         for i in range(200)]
    gt = [wire.encode_gossip(f"agent-{i:05d}", 7, 1000 + i, 0, 0.5, 160.0, 1.7e9, [0.01 * j for j in range(23)])
          for i in range(200)]
    tm = [telemetry(wire, i) for i in range(200)]
    he = [wire.encode_hello(f"agent-{i:05d}", 1.7e9, 0.003, 0.45, 1.66, [f"agent-{j:05d}" for j in range(8)],
                            "0.1.0") for i in range(200)]
    base = {"k": "g", "v": 1, "src": "a", "r": 1, "q": 2, "m": 0, "y": 0.5, "z": 0.25, "ts": 1.0}
    bad = [{"y": math.nan}, {"y": -1.0}, {"r": True}, {"v": 2}, {"k": "tm"}, {"src": "a/b"}, {"x": 1},
           {"z": math.inf}, {"ts": "now"}, {"m": 3}]
    junk = [msgpack.packb({**base, **b}) for b in bad] + [msgpack.packb(base)[:-3], b"\xc1", b""]
    return {"gossip": g, "gossip_totals": gt, "telemetry": tm, "hello": he, "junk": junk * 16}


def decoder(wire, mix: str):
    d = {"gossip": wire.decode_gossip, "gossip_totals": wire.decode_gossip, "telemetry": wire.decode_telemetry,
         "hello": wire.decode_hello, "junk": wire.decode_gossip}[mix]

    def run(frames):
        for raw in frames:
            try:
                d(raw)
            except wire.Drop:
                pass
    return d, run


def outcome(fn, drop, raw):
    try:
        out = fn(raw)
    except drop:
        return "drop"
    return out


def rate(run, frames, seconds: float) -> float:
    n, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        run(frames)
        n += len(frames)
    return n / (time.perf_counter() - t0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seconds", type=float, default=1.0, help="time per mix, per decoder, per round")
    ap.add_argument("--before", default="12d2f04", help="the commit holding the hand-written decoders")
    ap.add_argument("--out", type=Path, default=RESULTS / "schema.json")
    args = ap.parse_args()

    from edge_agent import wire as after
    before = load_before(args.before)
    mixes = frame_mixes(after)
    rows = []
    old_auth = load_before(args.before, "edge_agent/auth.py")
    from edge_agent import envelope
    cmd = {"epoch": 1.7e9, "speedup": 1.0, "alpha": 0.7, "mode": "desync", "n": 300,
           "slots": {f"agent-{i:05d}": i for i in range(300)}}
    p = msgpack.packb({"kind": "cmd", "fleet": "f", "seq": 1, "issued": 1.7e9, "expires": 1.7e9 + 60, "body": cmd})

    def before_payload(p):   # what auth.py's verifier did with a verified payload's bytes
        o = msgpack.unpackb(p, **old_auth.PAYLOAD_UNPACK_LIMITS["cmd"])
        return old_auth.validate_body(o["body"])

    def after_payload(p):
        return envelope.open_payload(p, "cmd", "f", 3600.0)["body"]
    assert before_payload(p) == after_payload(p)
    payloads = [p] * 20
    rb = ra = 0.0
    for _ in range(5):
        rb = max(rb, rate(lambda ps: [before_payload(x) for x in ps], payloads, args.seconds))
        ra = max(ra, rate(lambda ps: [after_payload(x) for x in ps], payloads, args.seconds))
    rows.append({"mix": "cmd_payload", "before_per_s": round(rb), "after_per_s": round(ra),
                 "ratio": round(ra / rb, 3)})
    print(f"{'cmd_payload':14s} before {rb:12,.0f}/s   after {ra:12,.0f}/s   × {ra / rb:5.2f}", flush=True)
    for mix, frames in mixes.items():
        fb, run_b = decoder(before, mix)
        fa, run_a = decoder(after, mix)
        for raw in frames:      # the same verdict on every frame (values equal where accepted)
            ob, oa = outcome(fb, before.Drop, raw), outcome(fa, after.Drop, raw)
            if isinstance(ob, dict):
                ob = {**ob, "offer": list(ob["offer"])} if "offer" in ob else ob
            assert ob == oa, (mix, raw, ob, oa)
        rb = ra = 0.0
        for _ in range(5):
            rb = max(rb, rate(run_b, frames, args.seconds))
            ra = max(ra, rate(run_a, frames, args.seconds))
        rows.append({"mix": mix, "before_per_s": round(rb), "after_per_s": round(ra), "ratio": round(ra / rb, 3)})
        print(f"{mix:14s} before {rb:12,.0f}/s   after {ra:12,.0f}/s   × {ra / rb:5.2f}", flush=True)
    commit = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--short", "HEAD"], capture_output=True,
                            text=True).stdout.strip()
    import os
    out = {"benchmark": "schema", "before": args.before, "commit": commit, "python": platform.python_version(),
           "loadavg": os.getloadavg(),
           "seconds": args.seconds, "rows": rows}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(out, indent=2) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
