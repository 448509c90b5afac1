"""The safety layer below the law (edge_agent.io.safety), the sensors (edge_agent.io.sensors) and
the [io] table (tclbase.schema.io), offline: the relay guard under a law asking for 2 Hz
switching, each sensor fault to its safe state, the watchdog on a file standing in for
/dev/watchdog, the DS18B20 read by w1thermsensor from a fake sysfs tree."""

from __future__ import annotations

import pytest

from edge_agent.config import AgentConfig, agent_config
from edge_agent.io.bench import Room, w1_slave_text, write_atomic
from edge_agent.io.safety import FALLBACK, OFF, OK, RelayGuard, SensorSupervisor, Watchdog
from edge_agent.io.sensors import FileSensor, Outdoor, SensorError, W1Sensor
from edge_agent.io.timesync import ClockOffset
from tclbase.errors import ConfigError
from tclbase.schema.io import IndoorTable, OutdoorTable, SafetyTable

pytestmark = pytest.mark.offline


def test_relay_guard_holds_a_2hz_law_to_its_lockouts():
    counts: dict = {}
    g = RelayGuard(min_on=60.0, min_off=90.0, max_per_hour=10.0, counts=counts)
    applied, t, want = [], 0.0, 0
    while t < 4 * 3600.0:                 # 4 device hours of a law toggling every 0.25 s
        want ^= 1
        applied.append((t, g.request(want, t)))
        t += 0.25
    changes = [(t, s) for (t, s), (_, p) in zip(applied[1:], applied) if s != p]
    assert g.breaks == 0
    runs = [(b[0] - a[0], a[1]) for a, b in zip(changes, changes[1:])]
    assert all(d >= 60.0 - 1e-9 for d, s in runs if s == 1), "an ON run shorter than min_on"
    assert all(d >= 90.0 - 1e-9 for d, s in runs if s == 0), "an OFF run shorter than min_off"
    starts = [t for t, s in changes if s == 1]
    for i, t0 in enumerate(starts):
        assert sum(1 for t1 in starts[i:] if t1 < t0 + 3600.0) <= 10
    assert counts["relay_held_min_on"] > 0 and counts["relay_held_min_off"] > 0 and counts["relay_held_rate"] > 0
    assert counts["relay_switches"] == len(changes) + (1 if applied[0][1] else 0)


def _sup(**kw) -> tuple[SensorSupervisor, dict]:
    counts: dict = {}
    cfg = SafetyTable(max_age_s=30.0, stuck_s=100.0, fault_timeout_s=200.0, recover_readings=3, **kw)
    return SensorSupervisor(cfg, counts, 0.0), counts


def test_supervisor_missing_sensor_falls_back_then_off_then_recovers():
    s, c = _sup()
    for t in range(0, 30, 5):
        s.observe(25.0 + t / 100, None, float(t), False)
    assert s.state == OK and s.good == pytest.approx(25.25)
    t = 30.0
    while s.state == OK:                     # pulled: every read fails
        t += 5
        s.observe(None, "missing", t, False)
    assert s.state == FALLBACK and t - 25.0 > 30.0 and t - 25.0 <= 35.0
    t_fault = t
    while s.state == FALLBACK:
        t += 5
        s.observe(None, "missing", t, False)
    assert s.state == OFF and 200.0 <= t - t_fault <= 205.0
    assert c["sensor_alarms"] == 1 and c["sensor_off"] == 1 and c["sensor_fault_missing"] > 40
    for _ in range(2):
        t += 5
        s.observe(24.0 + t / 1000, None, t, False)
    assert s.state == OFF                    # not yet: recover_readings = 3 in a row
    s.observe(24.5, None, t + 5, False)
    assert s.state == OK and c["sensor_recovered"] == 1


@pytest.mark.parametrize("bad", [float("nan"), 150.0, -60.0])
def test_supervisor_out_of_range_is_garbage(bad):
    s, c = _sup()
    for t in range(0, 20, 5):
        s.observe(25.0 + t / 100, None, float(t), True)
    for t in range(20, 80, 5):
        s.observe(bad, None, float(t), True)
    assert s.state == FALLBACK and c["sensor_fault_range"] == 12 and s.good == pytest.approx(25.15)


def test_supervisor_stuck_only_while_the_relay_ran():
    s, c = _sup()
    for t in range(0, 20, 5):
        s.observe(25.0 + t / 100, None, float(t), False)
    for t in range(20, 250, 5):              # constant with the relay OFF: a room at rest, not (yet) stuck
        s.observe(26.0, None, float(t), False)
    assert s.state == OK and "sensor_fault_stuck" not in c
    t = 250
    while s.state == OK:                     # constant while the compressor runs: stuck
        s.observe(26.0, None, float(t), True)
        t += 5
    assert s.state == FALLBACK and c["sensor_fault_stuck"] >= 1 and t - 250 <= 110
    q, c = _sup()
    for t in range(0, 1000, 5):              # constant for 3 x stuck_s with the relay OFF: stuck too
        q.observe(26.0 + (t < 10) * t / 100, None, float(t), False)
        if q.state != OK and t > 20:
            break
    assert q.state == FALLBACK and c["sensor_fault_stuck"] == 1 and 300 <= t <= 315


def test_watchdog_on_a_stand_in_file(tmp_path):
    p = tmp_path / "watchdog"
    p.write_bytes(b"")
    c: dict = {}
    w = Watchdog(str(p), 1.0, c)
    for m in (0.0, 0.5, 1.0, 1.2, 2.5):
        w.kick(m)
    assert p.read_bytes() == b"\0\0\0" and c["watchdog_kicks"] == 3
    w.disarm()
    assert p.read_bytes() == b"\0\0\0V"
    with pytest.raises(OSError, match="io.watchdog.path"):
        Watchdog(str(tmp_path / "no" / "dev"), 1.0, c)


def test_ds18b20_through_w1thermsensor_on_a_fake_sysfs_tree(tmp_path):
    room = Room(tmp_path, "0000075a1b2c", pin=5, P=1.66, R=2.0, C=0.4, Ta=32.0, T0=23.4)
    sensor = W1Sensor(IndoorTable(kind="ds18b20", sensor_id="0000075a1b2c", w1_dir=str(tmp_path)))
    assert sensor.read() == pytest.approx(23.375)           # 1/16 °C steps, as the chip reports
    first = W1Sensor(IndoorTable(kind="ds18b20", w1_dir=str(tmp_path)))   # no id: the only sensor
    assert first.read() == pytest.approx(23.375)
    for fault, reason in (("crc", "not_ready"), ("reset", "not_ready"), ("garbage", "garbage"), ("pulled", "missing")):
        room.fault = fault
        room.write()
        with pytest.raises(SensorError) as e:
            sensor.read()
        assert e.value.reason == reason, fault
    room.fault = None
    room.write()
    assert sensor.read() == pytest.approx(23.375)
    room.fault = "hot"                        # a number the supervisor judges out of range
    room.write()
    assert sensor.read() == pytest.approx(125.0)


def test_file_sources(tmp_path):
    f = tmp_path / "t"
    with pytest.raises(SensorError, match="missing"):
        FileSensor(str(f)).read()
    f.write_text("garbage\n")
    with pytest.raises(SensorError) as e:
        FileSensor(str(f)).read()
    assert e.value.reason == "garbage"
    write_atomic(f, "21.5\n")
    assert FileSensor(str(f)).read() == 21.5
    out = Outdoor(OutdoorTable(kind="file", path=str(f), max_age_s=10.0))
    assert out.value() == 21.5
    assert out.value(now=f.stat().st_mtime + 11.0) is None and out.last_error == "stale"
    assert Outdoor(OutdoorTable(kind="fixed", value=35.0)).value() == 35.0
    assert Outdoor(OutdoorTable()).value() is None
    assert w1_slave_text(-0.5).splitlines()[1].endswith("t=-500")


@pytest.mark.parametrize("io, field", [
    ({"relay": {"pin": 64}}, "io.relay.pin"),
    ({"relay": {"kind": "spi"}}, "io.relay.kind"),
    ({"indoor": {"kind": "file"}}, "io.indoor.path"),
    ({"indoor": {"sensor_id": "28-xyz"}}, "io.indoor.sensor_id"),
    ({"outdoor": {"kind": "fixed"}}, "io.outdoor.value"),
    ({"safety": {"t_min": 30.0, "t_max": 10.0}}, "io.safety.t_max"),
    ({"safety": {"min_on_s": -1.0}}, "io.safety.min_on_s"),
    ({"watchdog": {"period_s": 0}}, "io.watchdog.period_s"),
    ({"backend": "gpio"}, "io.backend"),
    ({"relay": {"pinn": 3}}, "io.relay.pinn"),
])
def test_io_table_errors_name_the_field(io, field):
    with pytest.raises(ConfigError) as e:
        agent_config({"agent": {"id": "a"}, "io": io})
    assert field in str(e.value), str(e.value)


def test_io_table_defaults_and_paths(tmp_path):
    cfg = agent_config({"agent": {"id": "a"}})
    assert cfg.io.backend == "emulated" and cfg.io.clock_bound_s == 0.0
    cfg = agent_config({"agent": {"id": "a"}, "io": {"backend": "device", "indoor": {"kind": "file", "path": "t.txt"},
                                                       "outdoor": {"kind": "file", "path": "/abs/ta"}}}, tmp_path)
    assert cfg.io.indoor.path == str(tmp_path / "t.txt") and cfg.io.outdoor.path == "/abs/ta"
    assert cfg.io.clock_bound_s == 1.0
    assert AgentConfig(id="b", io={"backend": "device", "max_clock_offset_s": 0.0}).io.clock_bound_s == 0.0


def test_clock_offset_minimum_filter():
    c = ClockOffset()
    c.add(100.0, 105.0)                         # a fetched command 5 s old: not judged alone
    assert c.estimate(105.0) is None and not c.beyond(1.0, 105.0)
    c.add(110.0, 110.02)
    c.add(112.0, 112.01)
    assert c.estimate(112.0) == pytest.approx(0.01) and not c.beyond(1.0, 112.0)
    d = ClockOffset()
    for k in range(4):                          # a clock 3 s ahead of the coordinator's
        d.add(100.0 + k, 103.0 + k + 0.01 * k)
    assert d.estimate(104.0) == pytest.approx(3.0) and d.beyond(1.0, 104.0) and not d.beyond(0.0, 104.0)
    assert d.estimate(104.0 + 700.0) is None    # old samples are forgotten


class Bme280Registers:
    """A BME280's register map on an I2C bus (the datasheet's compensation example, §4.2.3:
    dig_T1 27504, dig_T2 26435, dig_T3 -1000, adc_T 519888 → 25.08 °C), answering smbus2's calls."""

    def __init__(self, bus_no: int, address: int = 0x76) -> None:
        self.address = address
        self.regs = dict.fromkeys(range(0x80, 0x100), 0)
        for reg, word in ((0x88, 27504), (0x8A, 26435), (0x8C, -1000 & 0xFFFF), (0x8E, 36477)):
            self.regs[reg], self.regs[reg + 1] = word & 0xFF, word >> 8
        self.set_adc_t(519888)
        self.present = True

    def set_adc_t(self, adc: int) -> None:
        self.regs[0xFA], self.regs[0xFB], self.regs[0xFC] = adc >> 12, (adc >> 4) & 0xFF, (adc & 0xF) << 4

    def _check(self, addr: int) -> None:
        if addr != self.address or not self.present:
            raise OSError(121, "Remote I/O error")

    def read_word_data(self, addr, reg):
        self._check(addr)
        return self.regs[reg] | self.regs[reg + 1] << 8

    def read_byte_data(self, addr, reg):
        self._check(addr)
        return self.regs[reg]

    def write_byte_data(self, addr, reg, value):
        self._check(addr)
        self.regs[reg] = value

    def read_i2c_block_data(self, addr, reg, n):
        self._check(addr)
        return [self.regs[reg + i] for i in range(n)]

    def close(self) -> None:
        pass


def test_bme280_through_rpi_bme280_on_a_register_map():
    from edge_agent.io.sensors import Bme280Sensor

    chip = Bme280Registers(1)
    s = Bme280Sensor(IndoorTable(kind="bme280", i2c_bus=1), bus_factory=lambda n: chip)
    assert s.read() == pytest.approx(25.08, abs=0.01)
    chip.present = False                         # unplugged: EREMOTEIO
    with pytest.raises(SensorError) as e:
        s.read()
    assert e.value.reason == "missing"
    chip.present = True
    assert s.read() == pytest.approx(25.08, abs=0.01)
    wrong = Bme280Sensor(IndoorTable(kind="bme280", i2c_address=0x77), bus_factory=lambda n: chip)
    with pytest.raises(SensorError, match="0x77"):
        wrong.read()
    with pytest.raises(SensorError, match="i2c-250"):   # the real smbus2, a bus this machine has not
        Bme280Sensor(IndoorTable(kind="bme280", i2c_bus=250)).read()
