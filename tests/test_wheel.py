"""The distribution: an sdist and a wheel built from this checkout, and the wheel installed into a clean venv.

``python -m build`` makes the sdist from a copy of the checkout (its tracked and untracked-but-not-ignored
files, so the build leaves nothing in the tree) and the wheel from that sdist, which proves the sdist is
complete. The wheel must hold every file of the packages and the firmware project (``firmware/`` ships
as ``tclfleet/firmware/sources``). A venv with no system site-packages gets the wheel with ``--no-deps``
plus the four small modules the CLI imports (numpy, msgpack, msgspec, pyserial, at the development
venv's versions so pip's cache serves them); from a folder outside the checkout it must report its
version, find the firmware sources, hold the scenarios, the dashboard and the coordinator's models,
and refuse ``simulate`` naming ``[sim]``. 10-25 s; ``TCLFLEET_SKIP_LEAN_INSTALL=1`` skips the venv
part (no package index). The build and venv tests are marked ``slow``; the fast ones check the firmware
locator in the development venv.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import tarfile
import tomllib
import venv
import zipfile
from importlib import metadata
from pathlib import Path

import pytest

from tclbase import __version__
from tclfleet.firmware import FIRMWARE_DIR, build, flash

ROOT = Path(__file__).resolve().parents[1]
PACKAGE_DIRS = ("tclbase", "tclfleet", "edge_agent", "coordinator", "deploy")
SOURCES = "tclfleet/firmware/sources"                     # firmware/ inside the wheel
RUNTIME = ("numpy", "msgpack", "msgspec", "pyserial")    # what building the parser and `flash` import


def _checkout_files() -> list[str]:
    """Tracked files and new ones not ignored (what the next commit would hold), present on disk."""
    r = subprocess.run(["git", "-C", str(ROOT), "ls-files", "-co", "--exclude-standard", "-z"],
                       capture_output=True, text=True, timeout=60)
    if r.returncode != 0:
        pytest.skip("not a git checkout: the sdist is built from the checkout's files")
    return sorted(f for f in r.stdout.split("\0") if f and (ROOT / f).is_file() and "__pycache__" not in f)


@pytest.fixture(scope="module")
def dist(tmp_path_factory):
    """(wheel, sdist, build log, the checkout's files)."""
    tmp = tmp_path_factory.mktemp("dist")
    files = _checkout_files()
    src = tmp / "src"
    for f in files:
        (src / f).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(ROOT / f, src / f)
    # no isolation: the development venv's setuptools (the [test] extra) builds it, with no index
    r = subprocess.run([sys.executable, "-m", "build", "--no-isolation", "--outdir", str(tmp / "out"), str(src)],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    wheels, sdists = sorted((tmp / "out").glob("*.whl")), sorted((tmp / "out").glob("*.tar.gz"))
    assert len(wheels) == len(sdists) == 1, list((tmp / "out").iterdir())
    yield wheels[0], sdists[0], r.stdout + r.stderr, files
    shutil.rmtree(tmp, ignore_errors=True)


@pytest.mark.slow
def test_wheel_and_sdist_names_carry_the_version(dist):
    wheel, sdist, _, _ = dist
    assert wheel.name == f"tclfleet-{__version__}-py3-none-any.whl"
    assert sdist.name == f"tclfleet-{__version__}.tar.gz"
    meta = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    assert meta["version"] == __version__


@pytest.mark.slow
def test_wheel_holds_every_file_of_the_packages_and_the_firmware(dist):
    wheel, _, log, files = dist
    names = set(zipfile.ZipFile(wheel).namelist())
    want = {f for f in files if f.split("/", 1)[0] in PACKAGE_DIRS}
    want |= {f"{SOURCES}/{f.removeprefix('firmware/')}" for f in files
             if f.startswith("firmware/") and not f.endswith(".gitignore")}
    assert not want - names, sorted(want - names)
    assert f"{SOURCES}/platformio.ini" in names and f"{SOURCES}/lib/tclcore/tclcore.h" in names
    assert not [n for n in names if n.startswith((f"{SOURCES}/build/", f"{SOURCES}/.pio/"))]
    assert "is absent from the `packages` configuration" not in log   # every shipped folder is listed


@pytest.mark.slow
def test_sdist_holds_the_firmware_project(dist):
    _, sdist, _, files = dist
    with tarfile.open(sdist) as t:
        names = {n.split("/", 1)[1] for n in t.getnames() if "/" in n}
    assert {f for f in files if f.startswith("firmware/") and not f.endswith(".gitignore")} <= names
    assert {"pyproject.toml", "README.md", "LICENSE"} <= names


# --------------------------------------------------------------------------------------- the locator

def test_a_checkout_finds_its_own_firmware():
    assert build.firmware_sources() == FIRMWARE_DIR and (FIRMWARE_DIR / "platformio.ini").is_file()
    assert build.firmware_workdir() == FIRMWARE_DIR
    cmd = flash.upload_command("/dev/ttyACM0")
    assert cmd[cmd.index("-d") + 1] == str(FIRMWARE_DIR)


def test_packaged_sources_come_first_and_build_in_the_user_cache(tmp_path, monkeypatch):
    packaged = tmp_path / "sources"
    packaged.mkdir()
    (packaged / "platformio.ini").write_text("[platformio]\n")
    monkeypatch.setattr(build, "_packaged_sources", lambda: packaged)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    assert build.firmware_sources() == packaged
    assert build.firmware_workdir() == tmp_path / "cache" / "tclfleet" / f"firmware-{__version__}"
    assert str(packaged) in flash.upload_command("/dev/ttyACM0")


@pytest.mark.avr
def test_pio_builds_a_read_only_packaged_project(tmp_path, monkeypatch):
    """As from a wheel in a root-owned site-packages: `pio run` reads the project and writes nothing
    but the workspace in the user's cache."""
    from tclfleet.firmware import pio

    try:
        pio.pio_executable()
        import SCons  # noqa: F401
    except (pio.PioUnavailable, ImportError):
        pytest.skip("needs the [firmware] extra (platformio, scons)")
    if build.missing_tools():
        pytest.skip("AVR toolchain missing: " + ", ".join(build.missing_tools()))
    packaged = tmp_path / "sources"
    shutil.copytree(FIRMWARE_DIR, packaged, ignore=shutil.ignore_patterns(".pio", "build"))
    for p in [packaged, *packaged.rglob("*")]:
        p.chmod(p.stat().st_mode & ~0o222)
    before = sorted(packaged.rglob("*"))        # root ignores the modes: compare the listing too
    monkeypatch.setattr(build, "_packaged_sources", lambda: packaged)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    try:
        r = pio.run_pio(["run", "-e", "uno_offline"], capture_output=True, text=True, timeout=600)
        assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
        assert sorted(packaged.rglob("*")) == before
        elf = build.firmware_workdir() / ".pio" / "build" / "uno_offline" / "program.elf"
        assert elf.is_file() and elf.is_relative_to(tmp_path / "cache")
    finally:
        for p in [packaged, *packaged.rglob("*")]:
            p.chmod(p.stat().st_mode | 0o200)


def test_no_sources_is_a_clear_error(tmp_path, monkeypatch):
    monkeypatch.setattr(build, "_packaged_sources", lambda: tmp_path / "none")
    monkeypatch.setattr(build, "FIRMWARE_DIR", tmp_path / "firmware")
    with pytest.raises(build.SourcesMissing, match="firmware sources are missing"):
        build.firmware_sources()


# --------------------------------------------------------------------------------------- the venv

@pytest.fixture(scope="module")
def installed(dist, tmp_path_factory):
    """A clean venv holding the wheel (no dependencies but :data:`RUNTIME`); its bin/ dir."""
    if os.environ.get("TCLFLEET_SKIP_LEAN_INSTALL"):
        pytest.skip("TCLFLEET_SKIP_LEAN_INSTALL is set")
    tmp = tmp_path_factory.mktemp("wheelvenv")
    venv.EnvBuilder(with_pip=True, system_site_packages=False, clear=True).create(tmp / "venv")
    bin_dir = tmp / "venv" / "bin"
    pins = [f"{d}=={metadata.version(d)}" for d in RUNTIME]
    r = subprocess.run([str(bin_dir / "python"), "-m", "pip", "install", "-q", "--disable-pip-version-check",
                        "--no-deps", str(dist[0]), *pins], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    yield bin_dir
    shutil.rmtree(tmp, ignore_errors=True)


def _env(cache: Path) -> dict[str, str]:
    # no PYTHONPATH, no VIRTUAL_ENV: the venv's own install is what runs; builds go to a private cache
    return {**{k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")},
            "XDG_CACHE_HOME": str(cache)}


def _run(bin_dir: Path, tmp_path: Path, *args: str, exe: str = "tclfleet", timeout: float = 120):
    return subprocess.run([str(bin_dir / exe), *args], capture_output=True, text=True, timeout=timeout,
                          cwd=tmp_path, env=_env(tmp_path / "cache"))


@pytest.mark.slow
def test_installed_cli_version_and_help(installed, tmp_path):
    r = _run(installed, tmp_path, "--version")
    assert r.returncode == 0 and r.stdout.strip() == f"tclfleet {__version__}", r.stdout + r.stderr
    r = _run(installed, tmp_path, "--help")
    assert r.returncode == 0, r.stderr
    for cmd in ("simulate", "agent", "coordinator", "flash", "firmware", "fleet", "dashboard", "mqtt-gateway"):
        assert cmd in r.stdout, cmd
    r = _run(installed, tmp_path, "-c", "import tclfleet; print(tclfleet.__file__)", exe="python")
    assert str(installed.parent) in r.stdout, r.stdout + r.stderr    # the venv's copy, not the checkout


DATA_CHECK = """
from importlib import resources
from tclfleet.firmware.build import firmware_sources
src = firmware_sources()
print(src)
assert all((src / p).exists() for p in ("platformio.ini", "Makefile", "src/main.cpp", "lib/tclcore/tclcore.h",
                                         "test/test_core/test_main.cpp", "emu/tclemu.c")), sorted(src.rglob("*"))
scen = [p.name for p in resources.files("tclfleet").joinpath("scenarios").iterdir()]
assert "fleet_demo.toml" in scen and "case1.toml" in scen, scen
static = resources.files("tclfleet").joinpath("dashboard", "static")
assert all(static.joinpath(f).is_file() for f in ("index.html", "app.js", "app.css")), list(static.iterdir())
models = resources.files("coordinator").joinpath("models")
assert all(models.joinpath(f).is_file() for f in ("alpha_paper.pt", "alpha_paper.json", "alpha_mlp.pt")), \\
    list(models.iterdir())
assert resources.files("coordinator").joinpath("data", "pjm-regulation", "pjm-reg-2017-08.csv").is_file()
assert resources.files("deploy").joinpath("systemd", "tclfleet-agent@.service").is_file()
"""


@pytest.mark.slow
def test_installed_wheel_finds_firmware_and_data(installed, tmp_path):
    r = _run(installed, tmp_path, "-c", DATA_CHECK, exe="python")
    assert r.returncode == 0, r.stdout + r.stderr
    sources = Path(r.stdout.strip())
    assert sources.is_relative_to(installed.parent) and sources.as_posix().endswith(SOURCES), sources
    # `flash` would upload from the packaged project (a dry run needs neither board nor PlatformIO)
    r = _run(installed, tmp_path, "flash", "--serial-port", os.devnull, "--dry-run")
    assert r.returncode == 0 and f"-d {sources} " in r.stderr, r.stderr


@pytest.mark.avr
@pytest.mark.slow
def test_installed_wheel_builds_the_firmware_outside_site_packages(installed, tmp_path):
    """With the AVR toolchain there (Debian's, `make sysdeps`): the build reads the packaged sources and
    writes to the user's cache, never into the venv."""
    if build.missing_tools():
        pytest.skip("AVR toolchain missing: " + ", ".join(build.missing_tools()))
    r = _run(installed, tmp_path, "firmware", "build", timeout=300)
    assert r.returncode == 0, r.stdout + r.stderr
    assert f'"elf": "{tmp_path / "cache"}' in r.stdout, r.stdout
    assert not list((installed.parent / "lib").rglob("firmware.elf"))


@pytest.mark.slow
@pytest.mark.parametrize("args,extras", [
    (["simulate", "x.toml", "--no-plots"], "[sim] extra"),
    (["simulate", "x.toml"], "[sim] and [plots] extras"),
])
def test_installed_simulate_without_sim_names_the_extra(installed, tmp_path, args, extras):
    r = _run(installed, tmp_path, *args)
    assert r.returncode == 2, r.stdout + r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and f"tclfleet simulate needs the {extras}" in lines[0], r.stderr
