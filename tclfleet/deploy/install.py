"""Fleet bundles (``tclfleet deploy init``) and host installs (``tclfleet deploy install``).

A **bundle** is what the operator keeps on the admin machine (never on a device)::

    BUNDLE/roster.json              fleet, routers, principals (no secrets)
    BUNDLE/certs/                   ca.pem, ca.key (CA private key!), router-*.{pem,key}, client-*.{pem,key}
    BUNDLE/secrets/passwords.json   {username: password}, 0600
    BUNDLE/coordinator.toml         the coordinator's settings (α, follow, regulate), if the roster has one

An **install** copies onto one host only what its role needs, renders its Zenoh config with the
host's paths, and writes the systemd units and one environment file per instance::

    ROOT/etc/tclfleet/certs/ca.pem                 everyone (the CA *certificate* only)
    ROOT/etc/tclfleet/certs/{router,client}-X.*    its own certificate and key (0600)
    ROOT/etc/tclfleet/secrets/zenoh-users.txt      routers only (0600)
    ROOT/etc/tclfleet/zenoh/<user>.json5           its Zenoh config (0600: holds its password)
    ROOT/etc/tclfleet/keys/command.key[.pub]       command key: public half on agents (Ed25519)
    ROOT/etc/tclfleet/<role>-<name>.env            TCLFLEET_* environment of the unit instance
    ROOT/etc/tclfleet/coordinator-<fleet>.toml     coordinator: `tclfleet coordinator --config` (coordfile.py)
    ROOT/etc/systemd/system/tclfleet-<role>@.service
    ROOT/var/lib/tclfleet/                         state (replay counters, telemetry)

``ROOT`` defaults to ``/``; paths written *into* files are ``PATH_ROOT`` + the same layout
(``PATH_ROOT`` defaults to ``ROOT``, so an install into a temporary root is runnable in place;
give ``--path-root /`` when staging an image that will be mounted at ``/``).
"""

from __future__ import annotations

import json
import os
import secrets
import sys
from dataclasses import dataclass
from pathlib import Path

from tclbase.atomic import atomic_write
from tclbase.schema import SchemaError

from . import coordfile, iosetup, zconf
from .certs import make_certs

UNIT_ROLES = ("router", "agent", "worker", "bridge", "coordinator", "gateway")
UNITS_DIR = Path(__file__).resolve().parent.parent.parent / "deploy" / "systemd"


class InstallError(ValueError):
    """An install or bundle request that cannot be satisfied (message says why)."""


def _write(path: Path, text: str, mode: int) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write(path, text.encode(), mode, overwrite=True)


# ------------------------------------------------------------------------------------- bundle

def init_bundle(out: str | Path, roster: zconf.Roster, overwrite: bool = False, io: dict | None = None) -> list[Path]:
    """Write a bundle: roster, certificates (CA, one per router, one per client with mTLS) and
    random passwords for every principal; with ``io`` (an ``[io]`` table, ``iosetup.parse_spec``)
    the agents' ``io.toml``. Refuses to touch an existing bundle unless ``overwrite``."""
    out = Path(out)
    if (out / "roster.json").exists() and not overwrite:
        raise InstallError(f"{out} already holds a bundle (use --overwrite to replace it)")
    out.mkdir(parents=True, exist_ok=True)
    os.chmod(out, 0o700)
    hosts = {r.name: [r.host] for r in roster.routers}
    clients = [p.user for p in roster.principals] if roster.mtls else []
    made = make_certs(out / "certs", hosts, clients, overwrite=overwrite)
    pw = {u: secrets.token_urlsafe(24) for u in roster.users()}
    _write(out / "secrets" / "passwords.json", json.dumps(pw, indent=1) + "\n", 0o600)
    os.chmod(out / "secrets", 0o700)
    _write(out / "roster.json", json.dumps(roster.to_dict(), indent=1) + "\n", 0o644)
    written = [out / "roster.json", out / "secrets" / "passwords.json"]
    if any(p.role == "coordinator" for p in roster.principals):
        _write(out / coordfile.BUNDLE_FILE, coordfile.for_bundle(roster.fleet), 0o644)
        written.append(out / coordfile.BUNDLE_FILE)
    if io is not None:
        _write(out / iosetup.BUNDLE_FILE, "# the agents' [io] table (tclfleet deploy init --io)\n" + iosetup.to_toml(io),
               0o644)
        written.append(out / iosetup.BUNDLE_FILE)
    for w in made.values():
        written += [w.cert] + ([w.key] if w.key else [])
    return written


@dataclass
class Bundle:
    path: Path
    roster: zconf.Roster
    passwords: dict[str, str]

    @classmethod
    def load(cls, path: str | Path) -> Bundle:
        path = Path(path)
        roster = zconf.load_roster(path / "roster.json")
        try:
            pw = json.loads((path / "secrets" / "passwords.json").read_text())
        except (OSError, json.JSONDecodeError) as e:
            raise InstallError(f"{path}: cannot read secrets/passwords.json: {e}") from None
        missing = [u for u in roster.users() if u not in pw]
        if missing:
            raise InstallError(f"{path}: no password for {missing}")
        return cls(path, roster, pw)


# ------------------------------------------------------------------------------------- install

def _user_of(role: str, name: str) -> str:
    if role == "router":
        return f"router-{name}"
    if role == "coordinator":
        return "coordinator"
    return f"{role}-{name}"


def unit_text(role: str, python: str) -> str:
    """The systemd template unit of ``role`` for interpreter ``python`` (its venv holds tclfleet)."""
    src = UNITS_DIR / f"tclfleet-{role}@.service"
    return src.read_text().replace("@TCLFLEET@", f"{python} -m tclfleet.cli").replace("@PYTHON@", python)


def install(bundle: Bundle, role: str, name: str, root: str | Path = "/", path_root: str | Path | None = None,
            command_key: str | Path | None = None, serial_port: str = "/dev/ttyACM0", python: str | None = None,
            agent_config: str | Path | None = None, group: str | None = None) -> list[Path]:
    """Install instance ``name`` of ``role`` from ``bundle`` into ``root`` (see module docstring).

    ``group``: the services' group (``tclfleet``); when given (and we may chown), secret files
    become ``root:<group>`` 0640 so the unprivileged service can read them and nobody else."""
    gid = _gid(group)
    if role not in UNIT_ROLES:
        raise InstallError(f"role must be one of {UNIT_ROLES}, got {role!r}")
    ro = bundle.roster
    user = _user_of(role, name)
    if role == "router":
        ro.router(name)
    else:
        try:
            p = ro.principal(user)
        except zconf.RosterError:
            raise InstallError(f"{user!r} is not in the roster of {bundle.path}") from None
        if p.role != role:
            raise InstallError(f"{user!r} is a {p.role}, not a {role}")
    root = Path(root)
    base = Path(path_root) if path_root is not None else root
    etc_rel = Path("etc/tclfleet")
    etc, etc_ref = root / etc_rel, base / etc_rel
    paths = zconf.Paths(str(etc_ref))
    written: list[Path] = []

    def put(rel: str, data: bytes | str, mode: int) -> Path:
        dst = etc / rel
        dst.parent.mkdir(parents=True, exist_ok=True)
        secret = mode == 0o600
        atomic_write(dst, data.encode() if isinstance(data, str) else data, 0o640 if secret and gid is not None
                     else mode, overwrite=True)
        if secret and gid is not None:
            os.chown(dst, 0, gid)
        written.append(dst)
        return dst

    certs = bundle.path / "certs"
    put("certs/ca.pem", (certs / "ca.pem").read_bytes(), 0o644)
    own = f"router-{name}" if role == "router" else f"client-{user}"
    if role == "router" or ro.mtls:
        for ext, mode in (("pem", 0o644), ("key", 0o600)):
            src = certs / f"{own}.{ext}"
            if not src.exists():
                raise InstallError(f"bundle has no {src.name}")
            put(f"certs/{own}.{ext}", src.read_bytes(), mode)
    pw = bundle.passwords[user]
    if role == "router":
        cfg = zconf.router_config(ro, name, pw, paths)
        put("secrets/zenoh-users.txt", zconf.dictionary({u: bundle.passwords[u] for u in ro.users()}), 0o600)
    else:
        cfg = zconf.client_config(ro, user, pw, paths)
    put(f"zenoh/{user}.json5", zconf.dumps(cfg, f"{role} {name} of fleet {ro.fleet}"), 0o600)

    env = {"TCLFLEET_FLEET": ro.fleet, "TCLFLEET_ROLE": role, "TCLFLEET_NAME": name,
           "TCLFLEET_ZENOH_CONFIG": str(zpath_ref(etc_ref, user)),
           "TCLFLEET_CA": f"{paths.certs}/ca.pem", "TCLFLEET_STATE_DIR": str(base / "var/lib/tclfleet")}
    if role == "router":
        env["TCLFLEET_LISTEN"] = cfg["listen"]["endpoints"][0]
        env["TCLFLEET_ENDPOINTS"] = " ".join(cfg["connect"]["endpoints"])
    else:
        env["TCLFLEET_ENDPOINTS"] = " ".join(cfg["connect"]["endpoints"])
    if role == "router" or ro.mtls:
        env["TCLFLEET_CERT"] = f"{paths.certs}/{own}.pem"
        env["TCLFLEET_KEY"] = f"{paths.certs}/{own}.key"
    if role not in ("router", "gateway"):
        if command_key is None:
            raise InstallError(f"a {role} needs --command-key (agents verify every command with it)")
        env["TCLFLEET_COMMAND_KEY"] = str(_install_command_key(Path(command_key), role, etc, etc_ref, written, gid))
    if role == "agent":
        cfg_name = f"agent-{name}.toml"
        if agent_config is not None:
            put(cfg_name, Path(agent_config).read_bytes(), 0o644)
        elif not (etc / cfg_name).exists():
            put(cfg_name, f'# minimal agent config; see edge_agent/examples/agent.toml\n[agent]\nid = "{name}"\n'
                          f'fleet = "{ro.fleet}"\n', 0o644)
        env["TCLFLEET_AGENT_CONFIG"] = str(etc_ref / cfg_name)
        written += _install_io(bundle, root, etc / cfg_name, role, name)
    if role == "bridge":
        written += _install_io(bundle, root, None, role, name)
    if role == "gateway" and not (etc / f"gateway-{name}.toml").exists():
        put(f"gateway-{name}.toml", f'# tclfleet mqtt-gateway --config (tables: tclbase/schema/gateway.py; deploy/README.md)\n'
                                    f'[gateway]\nfleet = "{ro.fleet}"\nzenoh_config = "zenoh/{user}.json5"\n'
                                    f'# operator_key = "keys/operator.key"   # absent: read-only\n\n[mqtt]\n'
                                    f'# broker = "mqtts://broker.lan:8883"\n# username = "tclfleet-gateway"\n'
                                    f'# password_file = "secrets/mqtt.pass"\n', 0o644)
    if role == "gateway":
        env["TCLFLEET_GATEWAY_CONFIG"] = str(etc_ref / f"gateway-{name}.toml")
    state_ref = base / "var/lib/tclfleet"
    if role == "worker" and not (etc / f"worker-{name}.json").exists():
        # the spec of tclfleet.fleet.worker_main: edit agents (neighbours, tcl, law) as needed
        pr = ro.principal(user)
        spec = {"zenoh_config": env["TCLFLEET_ZENOH_CONFIG"], "endpoints": cfg["connect"]["endpoints"],
                "session_mode": "shared", "open_pace_s": 0.01, "transport": pr.transport, "host_name": name,
                "agents": [{"id": a, "fleet": ro.fleet, "neighbours": [], "law": {},
                            "command_key_file": env["TCLFLEET_COMMAND_KEY"],
                            "state_dir": str(state_ref / f"worker-{name}")} for a in ro.principal(user).agents]}
        if pr.transport == "host":
            # its grant (edge_agent.grants): the ids it may speak for, signed here with the fleet's
            # signing key (only its public half is installed); without one the other workers
            # cannot tell its agents from an impersonation
            from edge_agent.fleetkeys import load_key
            from edge_agent.grants import sign_grant

            key = load_key(command_key)
            if not key.can_sign:
                raise InstallError(f"worker {name} on the host transport: --command-key {command_key} is public-only; "
                                   "give the signing key (its grant is signed at install; agents get the .pub)")
            put(f"worker-{name}.grant", sign_grant(key, ro.fleet, name, pr.agents), 0o644)
            spec["host_grant_file"] = str(etc_ref / f"worker-{name}.grant")
        put(f"worker-{name}.json", json.dumps(spec, indent=1) + "\n", 0o644)
    if role == "coordinator":
        # `tclfleet coordinator --config` reads it (the unit passes TCLFLEET_COORDINATOR_CONFIG): the
        # bundle's settings with this install's key, Zenoh config and state paths
        try:
            text = coordfile.for_host(bundle.path / coordfile.BUNDLE_FILE, ro.fleet,
                                      Path(env["TCLFLEET_COMMAND_KEY"]), Path(env["TCLFLEET_ZENOH_CONFIG"]), base)
        except SchemaError as e:
            raise InstallError(str(e)) from None
        put(f"coordinator-{name}.toml", text, 0o644)
        env["TCLFLEET_COORDINATOR_CONFIG"] = str(etc_ref / f"coordinator-{name}.toml")
    if role == "bridge":
        env["TCLFLEET_SERIAL_PORT"] = serial_port
        env["TCLFLEET_BRIDGE_ARGS"] = ""
    put(f"{role}-{name}.env", "".join(f"{k}={_env_quote(v)}\n" for k, v in env.items()), 0o644)

    unit = root / "etc/systemd/system" / f"tclfleet-{role}@.service"
    unit.parent.mkdir(parents=True, exist_ok=True)
    atomic_write(unit, unit_text(role, python or sys.executable).replace("@ETC@", str(etc_ref))
                 .replace("@STATE@", str(base / "var/lib/tclfleet")).encode(), 0o644,
                 overwrite=True)
    written.append(unit)
    state = root / "var/lib/tclfleet"
    state.mkdir(parents=True, exist_ok=True)
    os.chmod(state, 0o750)
    return written


def install_many(bundle: Bundle, instances: list[tuple[str, str]], root: str | Path, **kw) -> list[Path]:
    """:func:`install` each ``(role, name)`` of ``instances`` into one root (a single-host fleet, a
    test rig); ``kw`` as for :func:`install` (``command_key`` is passed to every role but routers)."""
    key = kw.pop("command_key", None)
    return [p for role, name in instances
            for p in install(bundle, role, name, root=root, command_key=None if role == "router" else key, **kw)]


def _gid(group: str | None) -> int | None:
    if group is None:
        return None
    import grp

    try:
        gid = grp.getgrnam(group).gr_gid
    except KeyError:
        raise InstallError(f"group {group!r} does not exist (create it: groupadd --system {group})") from None
    if os.geteuid() != 0:
        raise InstallError("--group needs root (files are chowned to root:<group>)")
    return gid


def zpath_ref(etc_ref: Path, user: str) -> Path:
    return etc_ref / "zenoh" / f"{user}.json5"


def _install_command_key(src: Path, role: str, etc: Path, etc_ref: Path, written: list[Path],
                         gid: int | None = None) -> Path:
    """Agents get the verifying key only: an Ed25519 ``.pub``; an HMAC secret is shared by design
    (and then any agent could forge commands — prefer Ed25519, see the security model).

    With ``gid`` (``--group``) a secret key becomes ``root:<group>`` 0640, like every other secret,
    so that the unprivileged service can read it (``load_key`` accepts exactly that)."""
    from edge_agent.fleetkeys import KeyFileError, key_to_json, load_key

    try:
        key = load_key(src)
    except KeyFileError as e:
        raise InstallError(str(e)) from None
    if role == "coordinator":
        if not key.can_sign:
            raise InstallError(f"{src}: the coordinator needs the signing key, not a public-only key")
        text, name, mode = key_to_json(key), "command.key", 0o600
    elif key.alg == "ed25519":
        text, name, mode = key_to_json(key, public_only=True), "command.key.pub", 0o644
    else:
        text, name, mode = key_to_json(key), "command.key", 0o600
    dst = etc / "keys" / name
    dst.parent.mkdir(parents=True, exist_ok=True)
    secret = mode == 0o600
    atomic_write(dst, text.encode(), 0o640 if secret and gid is not None else mode, overwrite=True)
    if gid is not None:
        os.chown(dst, 0, gid if secret else 0)
    written.append(dst)
    return etc_ref / "keys" / name


def _env_quote(v: str) -> str:
    if all(c.isalnum() or c in "/._-:@+=," for c in v):
        return v
    return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'


def _install_io(bundle: Bundle, root: Path, agent_toml: Path | None, role: str, name: str) -> list[Path]:
    """A device's share of the bundle's ``io.toml``: the ``[io]`` table appended to the agent's TOML
    (unless it has one), udev rules, a unit drop-in with the device groups, ``setup-io.sh``; a bridge
    gets the udev rule of the Uno and its clones (``iosetup``)."""
    import tomllib

    src = bundle.path / iosetup.BUNDLE_FILE
    io = None
    if src.exists():
        try:
            io = iosetup.table(tomllib.loads(src.read_text())["io"])
        except (tomllib.TOMLDecodeError, KeyError, ValueError) as e:
            raise InstallError(f"{src}: {e}") from None
    out: list[Path] = []
    if role == "agent" and (io is None or not io.device):
        return out
    if agent_toml is not None and io is not None:
        text = agent_toml.read_text()
        if "io" not in tomllib.loads(text):
            atomic_write(agent_toml, (text.rstrip("\n") + "\n\n" + src.read_text()).encode(), 0o644, overwrite=True)
    rules = root / "etc/udev/rules.d" / iosetup.UDEV_FILE
    _write(rules, iosetup.udev_rules(io, serial=role == "bridge"), 0o644)
    out.append(rules)
    if role == "agent":
        d = root / "etc/systemd/system" / f"tclfleet-agent@{name}.service.d" / "io.conf"
        _write(d, iosetup.dropin(io), 0o644)
        script = root / "etc/tclfleet" / "setup-io.sh"
        _write(script, iosetup.setup_script(io), 0o755)
        out += [d, script]
    return out
