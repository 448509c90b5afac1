"""Key files as deploy/README.md sets them up (issue 26): following its ``chgrp -R G /etc/tclfleet &&
chmod -R g+rX /etc/tclfleet`` leaves ``command.key`` root:G 0640, which the service (a user of group
G) can load; ``deploy install --group G`` leaves the command key readable by the service; a
group-readable key for a group the service is not in, a world-readable key, and a writable public
key are refused with one line naming the file. Run as the unprivileged ``daemon`` user where it counts."""

from __future__ import annotations

import grp
import os
import pwd
import shutil
import stat
import subprocess
import sys
import tempfile
from pathlib import Path

import pytest

from edge_agent import fleetkeys
from edge_agent.fleetkeys import generate_key, save_key
from tclfleet.cli import main

from .test_install import bundle  # noqa: F401  (the fixture)

root_only = pytest.mark.skipif(os.geteuid() != 0, reason="chgrp/chown to another group and setuid need root")
LOAD = "import sys; from edge_agent.fleetkeys import load_key; k = load_key(sys.argv[1]); print(k.kid, k.can_sign)"


def _as_daemon(path: Path) -> subprocess.CompletedProcess:
    """What the service of group ``daemon`` sees: the user ``daemon`` reads the file (``cat``: the venv's
    interpreter lives under /root, which daemon cannot enter), then ``load_key`` judges it in a
    process whose only group is ``daemon``."""
    pw = pwd.getpwnam("daemon")
    r = subprocess.run(["cat", str(path)], user=pw.pw_uid, group=pw.pw_gid, extra_groups=[], capture_output=True,
                       timeout=30, cwd="/")
    if r.returncode != 0:
        return subprocess.CompletedProcess(r.args, r.returncode, "", r.stderr.decode(errors="replace"))
    return subprocess.run([sys.executable, "-c", LOAD, str(path)], group=pw.pw_gid, extra_groups=[],
                          capture_output=True, text=True, timeout=60)


@pytest.fixture
def shared_dir():
    """A folder the daemon user can traverse (pytest's tmp folders are 0700 root)."""
    d = Path(tempfile.mkdtemp(prefix="tclfleet-keys-", dir="/tmp"))
    os.chmod(d, 0o755)
    yield d
    shutil.rmtree(d, ignore_errors=True)


@root_only
def test_the_deploy_readme_permissions_load_for_the_service_group(shared_dir):
    etc = shared_dir / "etc/tclfleet"
    (etc / "keys").mkdir(parents=True)
    save_key(generate_key("ed25519", kid="cmd"), etc / "keys/command.key")
    # deploy/README.md, after rsync: give the group read access
    subprocess.run(["chgrp", "-R", "daemon", str(etc)], check=True)
    subprocess.run(["chmod", "-R", "g+rX", str(etc)], check=True)
    key = etc / "keys/command.key"
    assert stat.S_IMODE(key.stat().st_mode) == 0o640 and key.stat().st_gid == grp.getgrnam("daemon").gr_gid
    r = _as_daemon(key)
    assert r.returncode == 0 and r.stdout.split() == ["cmd", "True"], r.stderr
    # readable by a group this service is not in: refused, naming the file and the group
    os.chown(key, 0, grp.getgrnam("nogroup").gr_gid)
    # (root reads anything: load_key's own rule judges it, in a process whose only group is daemon)
    r = subprocess.run([sys.executable, "-c", LOAD, str(key)], capture_output=True, text=True, timeout=60,
                       group="daemon", extra_groups=[])
    assert r.returncode != 0 and str(key) in r.stderr and "'nogroup'" in r.stderr, r.stderr
    # world-readable: refused whoever reads it
    os.chown(key, 0, grp.getgrnam("daemon").gr_gid)
    os.chmod(key, 0o644)
    with pytest.raises(fleetkeys.KeyFileError, match="group or others"):
        fleetkeys.load_key(key)


@root_only
def test_install_group_leaves_the_command_key_readable_by_the_service(bundle, shared_dir):  # noqa: F811
    _, b, key, _, _ = bundle
    root = shared_dir / "r"
    assert main(["deploy", "install", "--bundle", str(b), "--root", str(root), "--role", "coordinator",
                 "--name", "demo", "--command-key", str(key), "--group", "daemon"]) == 0
    ck = root / "etc/tclfleet/keys/command.key"
    st = ck.stat()
    assert (stat.S_IMODE(st.st_mode), st.st_uid, st.st_gid) == (0o640, 0, grp.getgrnam("daemon").gr_gid)
    r = _as_daemon(ck)                    # the service user (here: daemon) loads it
    assert r.returncode == 0 and r.stdout.split() == ["k1", "True"], r.stderr
    # an agent gets the public half: 0644 root:root, loadable by the service too
    assert main(["deploy", "install", "--bundle", str(b), "--root", str(root), "--role", "agent", "--name", "a0",
                 "--command-key", str(key), "--group", "daemon"]) == 0
    pub = root / "etc/tclfleet/keys/command.key.pub"
    assert (stat.S_IMODE(pub.stat().st_mode), pub.stat().st_uid) == (0o644, 0)
    r = _as_daemon(pub)
    assert r.returncode == 0 and r.stdout.split() == ["k1", "False"], r.stderr


def test_writable_public_keys_are_refused_naming_the_file(tmp_path):
    save_key(generate_key("ed25519", kid="p"), tmp_path / "k.key")
    pub = tmp_path / "k.key.pub"
    assert not fleetkeys.load_key(pub).can_sign            # 0644: fine
    for mode in (0o666, 0o646, 0o664):
        os.chmod(pub, mode)
        with pytest.raises(fleetkeys.KeyFileError, match="public key file is writable by group or others") as e:
            fleetkeys.load_key(pub)
        assert str(pub) in str(e.value) and "\n" not in str(e.value)
    os.chmod(pub, 0o666)
    r = subprocess.run([sys.executable, "-m", "tclfleet.cli", "keys", "show", str(pub)], capture_output=True,
                       text=True, timeout=60)
    assert r.returncode == 2 and str(pub) in r.stderr and "writable" in r.stderr, r.stderr
    assert len(r.stderr.strip().splitlines()) == 1 and "Traceback" not in r.stderr
    # the coordinator's operator keys go through the same check
    from coordinator.requests import load_operator_keys

    with pytest.raises(ValueError, match="writable"):
        load_operator_keys([pub], generate_key(kid="f"))
