"""The foundation: codec bounds and errors, key expressions, Zenoh config checks, clocks and the rate timer."""

from __future__ import annotations

import threading
import time
from pathlib import Path

import msgspec
import pytest

from services.common.bus import BusError, zenoh_config
from services.common.clock import SimClock, WallClock, make_clock
from services.common.config import ConfigError, load_toml
from services.common.keys import Keys
from services.common.messages import CodecError, Message, Mm, Request, decode, encode, peek_id
from services.common.rate import RateTimer

from .conftest import ROOT


class Sample(Request, kw_only=True):
    x_mm: Mm
    tag: str = "a"


def test_decode_rejects_each_bad_input_naming_the_field():
    ok = decode(b'{"id":"r1","stamp_ns":5,"seq":1,"x_mm":2.5}', Sample)
    assert ok.x_mm == 2.5 and ok.id == "r1"
    cases = {
        b'{"id":"r1","stamp_ns":5,"seq":1,"x_mm":2.5,"extra":1}': ("invalid_message", "extra"),
        b'{"id":"r1","stamp_ns":5,"seq":1,"x_mm":"2"}': ("invalid_message", "$.x_mm"),
        b'{"id":"r1","stamp_ns":5,"seq":1,"x_mm":1e999}': ("invalid_message", "$.x_mm"),
        b'{"id":"r1","stamp_ns":5,"seq":1,"x_mm":NaN}': ("malformed", "malformed"),
        b'{"id":"r1","stamp_ns":5,"seq":1,"x_mm":20000}': ("invalid_message", "$.x_mm"),
        b'{"id":"r1","stamp_ns":-1,"seq":1,"x_mm":2}': ("invalid_message", "$.stamp_ns"),
        b'{"id":"","stamp_ns":1,"seq":1,"x_mm":2}': ("invalid_message", "$.id"),
        b'{"id":"r1","seq":1,"x_mm":2}': ("invalid_message", "stamp_ns"),
        b'{"id": "r1", ': ("malformed", "truncated"),
        b"[1, 2]": ("invalid_message", "object"),
    }
    for payload, (code, needle) in cases.items():
        with pytest.raises(CodecError) as ei:
            decode(payload, Sample)
        assert ei.value.code == code, payload
        assert needle in str(ei.value), (payload, str(ei.value))


def test_encode_refuses_values_the_type_rejects():
    with pytest.raises(CodecError, match="x_mm"):
        encode(Sample(id="r", stamp_ns=1, seq=0, x_mm=float("nan")))
    with pytest.raises(CodecError, match="x_mm"):
        encode(Sample(id="r", stamp_ns=1, seq=0, x_mm=1e9))
    data = encode(Sample(id="r", stamp_ns=1, seq=0, x_mm=1.0))
    assert decode(data, Sample) == Sample(id="r", stamp_ns=1, seq=0, x_mm=1.0)


def test_peek_id_recovers_the_request_id_from_bad_payloads():
    assert peek_id(b'{"id":"q7","bogus":true}') == "q7"
    assert peek_id(b"not json") is None
    assert peek_id(b'{"id":3}') is None


def test_every_message_type_carries_stamp_and_seq():
    import services.interfaces.kinematics as km
    import services.interfaces.motors as mm

    for mod in (km, mm):
        for name in dir(mod):
            obj = getattr(mod, name)
            if isinstance(obj, type) and issubclass(obj, Message) and obj is not Message:
                fields = set(obj.__struct_fields__)
                assert {"stamp_ns", "seq"} <= fields, name
                assert obj.__struct_config__.forbid_unknown_fields, name


def test_keys_live_under_the_prefix_and_reject_bad_prefixes():
    k = Keys("robotA")
    assert k.motors_cmd == "robotA/motors/cmd"
    assert k.alive("task") == "robotA/alive/task"
    assert Keys("lab/bay2").kinematics_state == "lab/bay2/kinematics/state"
    for bad in ("", "a//b", "a/*", "a/**", "sp ace", "/lead"):
        with pytest.raises(ValueError, match="prefix"):
            Keys(bad)


def test_zenoh_configs_are_explicit_and_fast_to_notice_loss(tmp_path: Path):
    for name in ("client.json5", "router.json5"):
        cfg = zenoh_config(ROOT / "configs/zenoh" / name)
        assert cfg.get_json("scouting/multicast/enabled") == "false"
    slow = tmp_path / "slow.json5"
    slow.write_text('{ mode: "client", transport: { link: { tx: { lease: 10000 } } } }')
    with pytest.raises(BusError, match="lease"):
        zenoh_config(slow)
    scout = tmp_path / "scout.json5"
    scout.write_text('{ mode: "client", scouting: { multicast: { enabled: true } }, '
                     'transport: { link: { tx: { lease: 500 } } } }')
    with pytest.raises(BusError, match="multicast"):
        zenoh_config(scout)
    broken = tmp_path / "broken.json5"
    broken.write_text("{ mode: ")
    with pytest.raises(BusError, match="invalid"):
        zenoh_config(broken)
    with pytest.raises(BusError, match="does not exist"):
        zenoh_config(tmp_path / "nope.json5")


def test_config_errors_name_the_file_and_field(tmp_path: Path):
    class Cfg(msgspec.Struct, forbid_unknown_fields=True):
        rate_hz: float = 100.0

    p = tmp_path / "c.toml"
    p.write_text("rate_hz = 'fast'\n")
    with pytest.raises(ConfigError, match=r"c\.toml.*rate_hz"):
        load_toml(p, Cfg)
    p.write_text("rate = 3\n")
    with pytest.raises(ConfigError, match="rate"):
        load_toml(p, Cfg)
    p.write_text("rate_hz = [\n")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_toml(p, Cfg)
    with pytest.raises(ConfigError, match="cannot read"):
        load_toml(tmp_path / "missing.toml", Cfg)


def test_clocks():
    c = SimClock(100)
    c.set_ns(50)  # never backwards
    assert c.now_ns() == 100
    c.advance_ns(5)
    assert c.now_ns() == 105
    with pytest.raises(ValueError):
        c.advance_ns(-1)
    assert abs(WallClock().now_ns() - time.time_ns()) < 1e9
    with pytest.raises(ValueError, match="clock"):
        make_clock("lunar")


def test_rate_timer_stops_at_once_when_the_stop_event_is_set():
    stop = threading.Event()
    t = RateTimer(0.5, stop)  # a 2 s period
    threading.Timer(0.05, stop.set).start()
    t0 = time.monotonic()
    assert t.wait() is False
    assert time.monotonic() - t0 < 1.0
    with pytest.raises(ValueError):
        RateTimer(0, stop)


def test_rate_timer_keeps_the_average_rate():
    stop = threading.Event()
    t = RateTimer(200.0, stop)
    t0 = time.monotonic()
    for _ in range(40):
        assert t.wait()
    # 40 periods of 5 ms: the deadlines are absolute, so the total cannot drift past a period or two.
    assert 0.19 <= time.monotonic() - t0 < 0.3
