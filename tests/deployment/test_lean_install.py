"""The lean (edge) install: ``pip install tclfleet`` with the base dependencies only.

An edge device runs an agent, the serial bridge and ``tclfleet deploy``; none of them may need
torch, scipy or matplotlib (the ``[dnn]``, ``[sim]`` and ``[plots]`` extras). The slow test builds a
clean venv (no system site-packages), installs this checkout with its base dependencies for real,
and in it runs the CLI, a Zenoh router, the networked coordinator and one agent session over
loopback; commands that need an extra must exit 2 naming it. The fast tests check the same import
boundary in the development venv, that ``tclbase.errors.EXTRAS`` matches pyproject.toml, that every
command's ``needs`` names the extra that brings it, and that docs/install.md states what pyproject.toml
pins and requires (Python versions, the pinned wheels per architecture).

The venv build takes ~10–20 s with pip's wheel cache warm (about 150 MB). Set
``TCLFLEET_SKIP_LEAN_INSTALL=1`` to skip it (e.g. on a machine without access to a package index).
"""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
import time
import tomllib
import venv
from pathlib import Path

import pytest
from helpers.zenoh_net import free_port

from tclbase.errors import EXTRAS, MissingExtra
from tclfleet.fleet.procs import wait_until

ROOT = Path(__file__).resolve().parents[2]
HEAVY = ("torch", "scipy", "matplotlib", "tqdm", "numba")
# what an edge device imports: the agent, its CLI and worker, the bridge, deploy, and the CLI's parser
EDGE_IMPORTS = ("import edge_agent.agent, edge_agent.cli, edge_agent.worker, tclfleet.firmware.bridge, "
                "tclfleet.deploy.cli, tclfleet.cli; tclfleet.cli.build_parser()")
CHECK_LEAN = (f"import sys; {EDGE_IMPORTS}; "
              f"heavy = sorted({{m.partition('.')[0] for m in sys.modules}} & {set(HEAVY)!r}); "
              "print(heavy); assert not heavy, heavy")
DIST_MODULE = {"scons": "SCons", "paho-mqtt": "paho", "rpi.bme280": "bme280"}  # distribution name -> top-level module, where they differ
TOOLING = {"test", "docs"}   # extras of the suite's and the docs site's tools: no command needs them
PYPROJECT = tomllib.loads((ROOT / "pyproject.toml").read_text())


def _dist(req: str) -> str:
    return re.match(r"[A-Za-z0-9_.-]+", req).group(0).lower()


def _named_extras(reqs: list[str]) -> set[str]:
    """The extras that ``tclfleet[a,b]`` requirements of ``reqs`` name."""
    return {e for r in reqs if r.startswith("tclfleet[") for e in r[len("tclfleet["):r.index("]")].split(",")}


def _expand(extras: set[str]) -> set[str]:
    """``extras`` and every extra they pull in, transitively."""
    opt = PYPROJECT["project"]["optional-dependencies"]
    seen: set[str] = set()
    todo = set(extras)
    while todo:
        e = todo.pop()
        seen.add(e)
        todo |= _named_extras(opt[e]) - seen
    return seen


# --------------------------------------------------------------------------------------- fast tests

def test_importing_the_agent_pulls_no_heavy_extra():
    """In the development venv (everything installed), the edge modules still import none of them."""
    r = subprocess.run([sys.executable, "-c", CHECK_LEAN], capture_output=True, text=True, cwd=ROOT, timeout=60)
    assert r.returncode == 0, r.stdout + r.stderr


def test_extras_table_matches_pyproject():
    meta = PYPROJECT["project"]
    opt = meta["optional-dependencies"]
    base = {_dist(d) for d in meta["dependencies"]}
    assert not base & {"torch", "scipy", "matplotlib", "tqdm", "numba", "platformio", "scons"}, base
    for extra, modules in EXTRAS.items():
        own = [d for d in opt[extra] if not d.startswith("tclfleet[")]
        assert sorted(modules) == sorted(DIST_MODULE.get(_dist(d), _dist(d)) for d in own), extra
    for extra, reqs in opt.items():
        assert _named_extras(reqs) <= set(opt), (extra, reqs)
        composite = all(r.startswith("tclfleet[") for r in reqs)
        assert extra in EXTRAS or extra in TOOLING or composite, f"[{extra}] brings modules EXTRAS does not list"
    # [all]: every extra a command needs, but GridLAB-D (a benchmark's, x86_64 only)
    assert _expand({"all"}) - {"all"} == set(opt) - TOOLING - {"all", "peers"}, opt["all"]
    assert {"openadr", "plots"} <= _expand({"coordinator"})
    assert {"sim", "dnn", "plots", "mqtt", "openadr"} <= _expand({"test"})       # what the suite exercises
    makefile = (ROOT / "Makefile").read_text()
    line = next(x for x in makefile.splitlines() if "pip install" in x and " -e " in x)
    named = set(re.search(r"\.\[([a-z,]+)\]", line).group(1).split(","))
    assert _expand(named) >= set(opt) - {"peers"}, line                    # `make test` and `make demo` need all


# (subcommand, a command line of it, the extras it must name when none is installed: its declared `needs`)
NEEDS = [
    ("simulate", ["simulate", "x.toml"], "[sim] and [plots] extras"),
    ("simulate", ["simulate", "x.toml", "--no-plots"], "[sim] extra"),
    ("reproduce", ["reproduce"], "[sim], [dnn] and [plots] extras"),
    ("regulate", ["regulate", "x.toml"], "[sim] and [plots] extras"),
    ("loadfollow", ["loadfollow", "x.toml"], "[sim] and [plots] extras"),
    ("dnn train", ["dnn", "train"], "[dnn] and [plots] extras"),
    ("dnn evaluate", ["dnn", "evaluate"], "[dnn] extra"),
    ("dnn predict", ["dnn", "predict", "--n", "10", "--p-norm", "50"], "[dnn] extra"),
    ("report", ["report", "x.db"], "[plots] extra"),
    ("fleet run", ["fleet", "run", "x.toml"], "[sim] and [plots] extras"),
    ("fleet report", ["fleet", "report", "runs/x"], "[plots] extra"),
    ("mqtt-gateway", ["mqtt-gateway"], "[mqtt] extra"),
]


def test_every_needs_names_the_extra_that_brings_it():
    """Each subcommand that declares `needs` is listed above; the message names extras whose
    requirements bring every module it needs."""
    from tclfleet.cli import _leaves, build_parser

    parser = build_parser()
    declared = {p.prog.removeprefix("tclfleet ") for p in _leaves(parser) if p.get_default("needs")}
    assert declared == {name for name, _, _ in NEEDS}
    opt = PYPROJECT["project"]["optional-dependencies"]
    for _, argv, extras in NEEDS:
        args = parser.parse_args(argv)
        needs = args.needs(args) if callable(args.needs) else args.needs
        msg = str(MissingExtra(args.command, list(needs)))
        assert msg.startswith(f"tclfleet {argv[0]} needs the {extras} ("), (argv, msg)
        named = set(re.search(r"pip install '\.\[([a-z,]+)\]'", msg).group(1).split(","))
        brought = {DIST_MODULE.get(_dist(d), _dist(d)) for e in _expand(named) for d in opt[e]}
        assert set(needs) <= brought, (argv, needs, named)


# --------------------------------------------------------------------------------------- docs/install.md

INSTALL_MD = ROOT / "docs" / "install.md"
_PIN_ROW = re.compile(r"^\|\s*`([A-Za-z0-9_.-]+)==([^`]+)`\s*\|([^|]*)\|([^|]*)\|([^|]*)\|", re.M)


def _pins() -> dict[str, tuple[str, str]]:
    """Every ``name==version`` requirement of pyproject.toml: name -> (version, where: base or the extra)."""
    meta = PYPROJECT["project"]
    out = {}
    for where, reqs in [("base", meta["dependencies"]), *meta["optional-dependencies"].items()]:
        for r in reqs:
            m = re.match(r"([A-Za-z0-9_.-]+)==([^\s;,]+)", r)
            if m:
                out[m.group(1).lower()] = (m.group(2), where)
    return out


def test_install_doc_states_what_pyproject_requires():
    doc = INSTALL_MD.read_text()
    meta = PYPROJECT["project"]
    assert f'requires-python = "{meta["requires-python"]}"' in doc
    tested = [c.rsplit(":: ", 1)[1] for c in meta["classifiers"] if re.fullmatch(r".*Python :: 3\.\d+", c)]
    line = next(x for x in doc.splitlines() if x.startswith("Tested on Python"))
    assert re.findall(r"3\.\d+", line.split(";")[0]) == tested, (line, tested)
    assert "Operating System :: POSIX :: Linux" in meta["classifiers"] and "Linux" in line
    # every extra has its row in the extras table, naming the extras it pulls in and (but for the tooling
    # extras, whose tools may change more often than the doc) each distribution it brings
    opt = meta["optional-dependencies"]
    for extra, reqs in opt.items():
        row = next((x for x in doc.splitlines() if x.startswith(f"| `[{extra}]`")), None)
        assert row, f"docs/install.md has no row for [{extra}]"
        want = {f"[{e}]" for e in _named_extras(reqs)}
        if extra not in TOOLING:
            want |= {_dist(r) for r in reqs if not r.startswith("tclfleet[")}
        assert all(w in row for w in want), (extra, sorted(w for w in want if w not in row))


def test_install_doc_pinned_wheels_match_pyproject():
    """The pins table: one row per ``==`` pin of pyproject.toml (same version, same extra), an answer for
    x86_64 and aarch64 each; a wheel file named for aarch64 matches the pin and the oldest Python;
    [all] may not pull a pin that has no aarch64 wheel (the doc says [all] installs there)."""
    doc = INSTALL_MD.read_text()
    rows = {m.group(1).lower(): m.groups()[1:] for m in _PIN_ROW.finditer(doc)}
    pins = _pins()
    assert set(rows) == set(pins), (sorted(rows), sorted(pins))
    oldest = PYPROJECT["project"]["requires-python"].removeprefix(">=").replace(".", "")
    for name, (version, x86, arm, where) in rows.items():
        want_version, want_where = pins[name]
        assert version == want_version, (name, version, want_version)
        assert where.strip() == ("base" if want_where == "base" else f"`[{want_where}]`"), (name, where)
        for answer in (x86, arm):
            assert answer.strip().split(":")[0].split(" ")[0] in {"yes", "no", "pure"}, (name, answer)
        wheel = re.search(r"`([^`]+\.whl)`", arm)
        if wheel:
            fname = wheel.group(1)
            assert fname.lower().startswith(f"{name.replace('-', '_')}-{version}-"), (name, fname)
            assert "aarch64" in fname, fname
            py = re.search(r"-cp(\d+)-", fname)
            assert py is None or int(py.group(1)) <= int(oldest) or "abi3" in fname, fname
    no_arm = {n for n, (_, _, arm, _) in rows.items() if arm.strip().startswith("no")}
    pulled = _expand({"all"})
    assert not {n for n in no_arm if pins[n][1] in pulled | {"base"}}, no_arm
    assert "[all]" in doc and "aarch64" in doc


# --------------------------------------------------------------------------------------- the venv

@pytest.fixture(scope="module")
def lean(tmp_path_factory):
    """A clean venv holding this checkout installed with its base dependencies; its bin/ dir."""
    if os.environ.get("TCLFLEET_SKIP_LEAN_INSTALL"):
        pytest.skip("TCLFLEET_SKIP_LEAN_INSTALL is set")
    tmp = tmp_path_factory.mktemp("lean")
    # a copy of what the wheel is built from, so the build leaves no build/ or egg-info in the checkout
    src = tmp / "src"
    src.mkdir()
    for f in ("pyproject.toml", "README.md", "LICENSE"):
        shutil.copy2(ROOT / f, src / f)
    for pkg in ("tclbase", "tclfleet", "edge_agent", "coordinator", "deploy", "firmware"):
        shutil.copytree(ROOT / pkg, src / pkg, ignore=shutil.ignore_patterns("__pycache__", "*.pyc", ".pio", "build"))
    env_dir = tmp / "venv"
    t0 = time.monotonic()
    venv.EnvBuilder(with_pip=True, system_site_packages=False, clear=True).create(env_dir)
    bin_dir = env_dir / "bin"
    r = subprocess.run([str(bin_dir / "python"), "-m", "pip", "install", "-q", "--disable-pip-version-check",
                        str(src)], capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    took = time.monotonic() - t0
    size = sum(p.stat().st_size for p in env_dir.rglob("*") if p.is_file() and not p.is_symlink())
    print(f"lean venv: {took:.1f} s, {size / 1e6:.0f} MB")
    yield bin_dir
    shutil.rmtree(tmp, ignore_errors=True)  # ~150 MB: not kept among pytest's last three base temps


def _run(lean: Path, *args: str, timeout: float = 60.0) -> subprocess.CompletedProcess:
    # cwd outside the checkout, no PYTHONPATH: the venv's own install is what runs
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}
    return subprocess.run([str(lean / "tclfleet"), *args], capture_output=True, text=True, timeout=timeout,
                          cwd=lean.parent, env=env)


def _popen(lean: Path, *args: str) -> subprocess.Popen:
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}
    return subprocess.Popen([str(lean / "tclfleet"), *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, cwd=lean.parent, env=env)


def _stop(p: subprocess.Popen) -> tuple[str, str]:
    if p.poll() is None:
        p.terminate()
    try:
        return p.communicate(timeout=10)
    except subprocess.TimeoutExpired:
        p.kill()
        return p.communicate(timeout=10)


@pytest.mark.slow
def test_base_install_has_no_heavy_extra(lean):
    py = str(lean / "python")
    r = subprocess.run([py, "-c", f"import importlib.util as u; print([m for m in {HEAVY!r} if u.find_spec(m)])"],
                       capture_output=True, text=True, cwd=lean.parent, timeout=60)
    assert r.returncode == 0 and r.stdout.strip() == "[]", r.stdout + r.stderr
    r = subprocess.run([py, "-c", CHECK_LEAN], capture_output=True, text=True, cwd=lean.parent, timeout=60)
    assert r.returncode == 0, r.stdout + r.stderr
    r = subprocess.run([py, "-c", "import tclfleet, sys; print(tclfleet.__file__)"], capture_output=True, text=True,
                       cwd=lean.parent, timeout=60)
    assert str(lean.parent) in r.stdout, r.stdout  # the installed copy, not the checkout


@pytest.mark.slow
@pytest.mark.parametrize("cmd", [[], ["agent"], ["bridge"], ["deploy"], ["deploy", "init"], ["keys"],
                                 ["coordinator"]])
def test_edge_commands_help(lean, cmd):
    r = _run(lean, *cmd, "--help")
    assert r.returncode == 0 and "usage: tclfleet" in r.stdout, r.stderr


@pytest.mark.slow
@pytest.mark.parametrize("cmd,extras", [
    (["simulate", "x.toml"], "[sim] and [plots] extras"),
    (["reproduce", "--quick"], "[sim], [dnn] and [plots] extras"),
    (["dnn", "predict", "--n", "10", "--p-norm", "50"], "[dnn] extra"),
    (["report", "x.db"], "[plots] extra"),
    (["fleet", "run", "x.toml"], "[sim] and [plots] extras"),
    (["mqtt-gateway"], "[mqtt] extra"),
    # the base coordinator runs (test_one_agent_session_on_the_base_install); its VEN needs the extra
    (["coordinator", "--fleet", "f", "--command-key", "x.key", "--openadr-vtn", "http://127.0.0.1:1/x", "--ven-name", "v"],
     "[openadr] extra"),
])
def test_commands_needing_an_extra_name_it(lean, cmd, extras):
    r = _run(lean, *cmd)
    assert r.returncode == 2, r.stdout + r.stderr
    assert f"tclfleet {cmd[0]} needs the {extras}" in r.stderr and "pip install '.[" in r.stderr, r.stderr
    assert "Traceback" not in r.stderr


@pytest.mark.slow
def test_one_agent_session_on_the_base_install(lean, tmp_path):
    """Router, coordinator and one agent, all from the lean venv, on loopback: the agent gossips,
    publishes telemetry and applies the coordinator's signed command."""
    from edge_agent import wire
    from tclbase.zsession import open_session, zenoh_config

    ep = f"tcp/127.0.0.1:{free_port()}"
    rcfg = tmp_path / "router.json5"
    rcfg.write_text(json.dumps({"mode": "router", "listen": {"endpoints": [ep]},
                                "scouting": {"multicast": {"enabled": False}}}))
    key = tmp_path / "fleet.key"
    r = _run(lean, "keys", "new", "--ed25519", "--out", str(key))
    assert r.returncode == 0 and key.with_suffix(".key.pub").is_file(), r.stderr
    r = _run(lean, "deploy", "check", str(rcfg))
    assert r.returncode == 0 and "router" in r.stdout, r.stderr

    procs: list[subprocess.Popen] = []
    frames: list[dict] = []
    try:
        router = _popen(lean, "deploy", "router", "--zenoh-config", str(rcfg))
        procs.append(router)
        assert router.stdout.readline().startswith("ready"), _stop(router)
        sess = open_session(lambda: zenoh_config(mode="client", connect=[ep]))
        sub = sess.declare_subscriber("tclfleet/lean/telemetry/*",
                                      lambda s: frames.append(wire.decode_telemetry(s.payload.to_bytes())))
        coord = _popen(lean, "coordinator", "--fleet", "lean", "--command-key", str(key), "--connect", ep,
                       "--speedup", "20", "--store", str(tmp_path / "coord.db"), "--duration", "30")
        procs.append(coord)
        agent = _popen(lean, "agent", "--id", "lean0", "--fleet", "lean", "--neighbours", "", "--zenoh-mode", "client",
                       "--connect", ep, "--speedup", "20", "--telemetry-hz", "5", "--duration", "12",
                       "--command-key", str(key.with_suffix(".key.pub")), "--status-every", "1")
        procs.append(agent)
        applied = lambda: any(f["cnt"].get("cmd_applied", 0) > 0 for f in frames)  # noqa: E731
        assert wait_until(applied, 25.0), (frames[-1:] or "no telemetry", _stop(agent), _stop(coord))
        out, err = agent.communicate(timeout=30)
        assert agent.returncode == 0, err
        lines = [json.loads(x) for x in out.splitlines()]
        assert lines[0]["agent"] == "lean0" and len(lines) >= 3 and lines[-1]["t"] > 0, out
        sub.undeclare()
        sess.close()
    finally:
        for p in reversed(procs):
            _stop(p)
    last = frames[-1]
    assert last["src"] == "lean0" and last["cnt"]["tx_telemetry"] > 0
