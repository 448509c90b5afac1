"""The schema layer (tclfleet/schema): one declaration per frame and file, errors that name the
field, docs generated from the declarations."""

from __future__ import annotations

import math

import msgpack
import msgspec
import pytest
from hypothesis import given
from hypothesis import strategies as st

from edge_agent import wire
from tclbase.keyexpr import check_name
from tclbase.schema import SchemaError, configs, convert, decode_msgpack, docs, faults, fields_table, frames, load_toml
from tclbase.schema.core import msgpack_decoder
from tclbase.schema.types import Name, first_bad_name

DECLARATIONS = [frames.Gossip, frames.Telemetry, frames.Hello, frames.Ctl, frames.Envelope, frames.CommandPayload,
                frames.SignalPayload, frames.CtlPayload, faults.FaultsTable, configs.AgentFile, configs.FaultsFile]


@pytest.mark.parametrize("t", DECLARATIONS, ids=lambda t: t.__name__)
def test_every_declaration_builds_a_decoder(t):
    assert msgpack_decoder(t) is msgpack_decoder(t)      # cached: built once


@given(st.text(max_size=70))
def test_name_type_is_check_name(s):
    try:
        check_name(s)
        ok = True
    except ValueError:
        ok = False
    try:
        msgspec.convert(s, Name)
        assert ok
    except msgspec.ValidationError:
        assert not ok



@given(st.lists(st.text(alphabet="ab.-_/\n é", max_size=66), max_size=8))
def test_names_are_checked_in_one_scan_as_one_by_one(names):
    # a command's slots are keyed by names checked in one regex scan: it must agree with check_name
    def ok(n):
        try:
            check_name(n)
            return True
        except ValueError:
            return False
    assert first_bad_name(names) == next((n for n in names if not ok(n)), None)


def test_a_command_names_its_bad_slot_key():
    body = dict(epoch=1.0, speedup=1.0, alpha=0.1, mode="desync", n=3, slots={"a": 0, "b/c": 1})
    with pytest.raises(SchemaError) as e:
        convert(body, frames.CommandBody, "body")
    assert e.value.reason == "schema" and e.value.path.startswith("slots") and "'b/c'" in e.value.message
    with pytest.raises(SchemaError) as e:
        convert({**body, "slots": {"a": 0, "b": 5}}, frames.CommandBody, "body")
    assert (e.value.reason, e.value.path) == ("range", "slots.b")

def test_a_frame_without_its_kind_is_dropped():
    """msgspec accepts a tagged Struct decoded on its own without its tag: the kind is a field."""
    o = msgpack.unpackb(wire.encode_gossip("a", 1, 1, 0, 1.0, 1.0, 1.0))
    del o["k"]
    with pytest.raises(wire.Drop) as e:
        wire.decode_gossip(msgpack.packb(o))
    assert e.value.path == "k"


@pytest.mark.parametrize("frame,path,reason", [
    ({"cons": {"y": math.nan}}, "cons.y", "nonfinite"),
    ({"cons": {"D": 2000}}, "cons.D", "range"),
    ({"cnt": {"x" * 65: 1}}, "cnt (a key)", "schema"),
    ({"offer": [0.1]}, "offer", "schema"),
    ({"mode": "turbo"}, "mode", "range"),
    ({"extra": 1}, "extra", "schema"),
])
def test_telemetry_errors_name_the_nested_field(frame, path, reason):
    good = msgpack.unpackb(wire.encode_telemetry(dict(
        src="a", ts=1.0, t=0.0, s=1, T=25.0, f=0.003, fnat=0.003, P=1.0, mode="sync", alpha=0.0, slot=0, guard=0,
        ovr=0, cons={"y": 1.0, "z": 1.0, "r": 0, "D": 2, "est": 0.003}, cnt={"ticks": 1}, duty=0.5, dnat=0.5,
        Prated=1.0, lock=0, offer=[0.0, 0.0], E=0.0)))
    wire.decode_telemetry(msgpack.packb(good))
    bad = {**good, **{k: ({**good[k], **v} if isinstance(v, dict) and k == "cons" else v) for k, v in frame.items()}}
    with pytest.raises(wire.Drop) as e:
        wire.decode_telemetry(msgpack.packb(bad))
    assert (e.value.path, e.value.reason) == (path, reason), str(e.value)


def test_ctl_frame_validates_the_whole_fault_spec():
    raw = wire.encode_ctl("faults", 3, faults={"partitions": [{"members": ["a"], "start_s": 5.0, "end_s": 1.0}]})
    with pytest.raises(wire.Drop) as e:
        wire.decode_ctl(raw)
    assert e.value.path == "faults.partitions[0].end_s" and e.value.reason == "range"
    with pytest.raises(wire.Drop) as e:
        wire.decode_ctl(wire.encode_ctl("neighbours", 3, faults={}))
    assert e.value.reason == "schema"


def test_toml_errors_name_file_and_field(tmp_path):
    p = tmp_path / "a.toml"
    p.write_text("[agent]\nid = 'a'\n[[faults.links]]\nsrc = 'a'\ndst = 'b'\ndelay_ms = -1\n")
    with pytest.raises(SchemaError) as e:
        load_toml(p, configs.AgentFile)
    assert str(e.value).startswith(f"{p}: faults.links[0].delay_ms: Expected `float` >= 0.0")
    p.write_text("[agent\n")
    with pytest.raises(SchemaError) as e:
        load_toml(p, configs.AgentFile)
    assert e.value.reason == "malformed" and str(p) in str(e.value)


def test_limits_are_enforced_on_sizes():
    with pytest.raises(SchemaError) as e:
        decode_msgpack(b"\x80" * 300, frames.Gossip, 256, "gossip")
    assert e.value.reason == "size"
    with pytest.raises(SchemaError) as e:
        convert({"agent": {"id": "a", "neighbours": [f"n{i}" for i in range(2000)]}}, configs.AgentFile, "x")
    assert e.value.path == "agent.neighbours"


def _fields(t, prefix=""):
    out = []
    for f in msgspec.inspect.type_info(t).fields:
        inner = f.type.type if isinstance(f.type, msgspec.inspect.Metadata) else f.type
        if isinstance(inner, msgspec.inspect.StructType):
            out += _fields(inner.cls, f"{prefix}{f.name}.")
        else:
            out.append(prefix + f.name)
    return out


@pytest.mark.parametrize("t", [frames.Telemetry, configs.AgentFile], ids=lambda t: t.__name__)
def test_fields_table_lists_every_field(t):
    rows = fields_table(t)
    assert [r[0] for r in rows] == _fields(t)
    assert all(len(r) == 5 for r in rows)
    assert all(r[4] for r in rows if t is frames.Telemetry), "every telemetry field has a meaning"


def test_docs_tables_are_generated_from_the_declarations():
    assert docs.stale() == [], "run: python -m tclbase.schema.docs"
    text = (docs.ROOT / "edge_agent" / "PROTOCOL.md").read_text()
    for name in ("frames.Gossip", "frames.Telemetry", "frames.Hello", "frames.Ctl", "frames.CommandBody",
                 "frames.SignalBody", "faults.FaultsTable"):
        assert f"<!-- schema: {name} -->" in text
    assert "<!-- schema: configs.AgentFile -->" in (docs.ROOT / "edge_agent" / "examples" / "README.md").read_text()
