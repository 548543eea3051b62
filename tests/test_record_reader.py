"""The recovering MCAP reader: round trip, truncated, corrupted, wrong-schema and non-MCAP files."""

from __future__ import annotations

import random
from pathlib import Path

import pytest
from mcap.reader import make_reader

from services.common.messages import encode
from services.interfaces.safety import Heartbeat
from services.record.reader import read_recording
from services.record.recorder import McapSink
from services.record.schemas import LIVELINESS, QUERY, SAMPLE

PER_CHUNK = 50


def heartbeat(i: int) -> bytes:
    return encode(Heartbeat(stamp_ns=1_000_000 + i * 1000, seq=i, client="task"))


def make(path: Path, n: int = 500, compression: str = "zstd") -> list[bytes]:
    """`n` heartbeats in chunks of PER_CHUNK, a liveliness event and a query at the start."""
    sink = McapSink(path, "swab", compression=compression)
    sink.write(LIVELINESS, "swab/alive/motors", b'{"key":"swab/alive/motors","kind":"put"}', recv_ns=1)
    sink.write(QUERY, "swab/task/cmd", b'{"cmd":"status","id":"a","stamp_ns":5,"seq":0}', recv_ns=2)
    out = []
    for i in range(n):
        data = heartbeat(i)
        out.append(data)
        sink.write(SAMPLE, "swab/safety/heartbeat", data, recv_ns=2_000_000 + i * 1000)
        if (i + 1) % PER_CHUNK == 0:
            sink.flush()
    sink.close()
    return out


def hb(res) -> list[bytes]:
    return [m.data for m in res.messages if m.topic == "swab/safety/heartbeat"]


def test_round_trip_and_standard_reader_agree(tmp_path: Path) -> None:
    p = tmp_path / "a.mcap"
    sent = make(p)
    res = read_recording(p)
    assert res.ok, res.errors
    assert res.complete and res.lost_messages == 0 and not res.lost_unknown
    assert hb(res) == sent
    m0 = next(m for m in res.messages if m.topic == "swab/safety/heartbeat")
    assert (m0.publish_time, m0.log_time, m0.encoding) == (1_000_000, 2_000_000, "json")
    kinds = {m.topic: m.kind for m in res.messages}
    assert kinds == {"swab/alive/motors": "liveliness", "swab/task/cmd": "query", "swab/safety/heartbeat": "sample"}
    assert next(m for m in res.messages if m.kind == "query").publish_time == 5
    ch = {c.topic: c for c in res.channels.values()}
    assert ch["swab/safety/heartbeat"].schema_name == "cruciswab.safety.Heartbeat"
    assert ch["swab/safety/heartbeat"].schema_encoding == "jsonschema"
    assert res.prefix == "swab"
    with open(p, "rb") as f:
        std = [m.data for _, c, m in make_reader(f).iter_messages() if c.topic == "swab/safety/heartbeat"]
    assert std == sent


@pytest.mark.parametrize("compression", ["zstd", "none"])
def test_truncated_anywhere_recovers_every_complete_chunk(tmp_path: Path, compression: str) -> None:
    p = tmp_path / "a.mcap"
    sent = make(p, compression=compression)
    whole = p.read_bytes()
    ends = _chunk_ends(whole)
    rng = random.Random(1)
    cuts = sorted({rng.randrange(1, len(whole)) for _ in range(60)} | {len(whole) - 1, 8, 9})
    for cut in cuts:
        q = tmp_path / "cut.mcap"
        q.write_bytes(whole[:cut])
        res = read_recording(q)  # never raises
        got = hb(res)
        assert got == sent[:len(got)], f"cut at {cut}: recovered messages are not a prefix"
        assert not res.ok and res.errors, f"cut at {cut}: no error reported"
        if cut > 8:
            assert "truncated" in " ".join(res.errors) or "without a footer" in " ".join(res.errors)
        if cut >= ends[-1] + 200:  # in the summary section: nothing lost
            assert got == sent and not res.lost_unknown and res.lost_messages == 0
        # Every chunk that ends before the cut is recovered whole.
        assert len(got) >= PER_CHUNK * sum(1 for e in ends if e <= cut), f"cut at {cut}"


def test_truncated_last_chunk_is_salvaged_and_counted(tmp_path: Path) -> None:
    p = tmp_path / "a.mcap"
    sent = make(p, n=120, compression="none")
    whole = p.read_bytes()
    q = tmp_path / "cut.mcap"
    # Cut in the middle of the third chunk (the one holding messages 100..119).
    third = whole.rfind(heartbeat(110))
    q.write_bytes(whole[:third + 10])
    res = read_recording(q)
    got = hb(res)
    assert got == sent[:110] and res.salvaged == 10
    assert res.lost_unknown and res.lost_bytes > 0
    assert any("is cut" in e for e in res.errors)


def test_corrupted_chunk_is_skipped_and_its_messages_counted(tmp_path: Path) -> None:
    p = tmp_path / "a.mcap"
    sent = make(p)
    data = bytearray(p.read_bytes())
    # Flip bytes inside the payload of the 4th heartbeat chunk (messages 150..199).
    res0 = read_recording(p)
    assert res0.ok
    start = _chunk_offsets(bytes(data))[3]
    rng = random.Random(7)
    for _ in range(5):
        i = start + 60 + rng.randrange(200)
        data[i] ^= 0xFF
    q = tmp_path / "bad.mcap"
    q.write_bytes(bytes(data))
    res = read_recording(q)
    assert not res.ok and res.chunks_lost == 1
    assert any(f"chunk at offset {start}" in e and "corrupted" in e for e in res.errors), res.errors
    assert hb(res) == sent[:150] + sent[200:]
    assert res.lost_messages == 50 and not res.lost_unknown


def test_corrupted_record_length_resyncs_to_the_next_chunk(tmp_path: Path) -> None:
    p = tmp_path / "a.mcap"
    sent = make(p)
    data = bytearray(p.read_bytes())
    start = _chunk_offsets(bytes(data))[2]
    data[start + 1:start + 9] = (2**40).to_bytes(8, "little")  # the length field of the chunk record
    q = tmp_path / "bad.mcap"
    q.write_bytes(bytes(data))
    res = read_recording(q)
    got = hb(res)
    assert got == sent[:100] + sent[150:]
    assert res.lost_unknown and any("skipped" in e for e in res.errors)


def test_lost_channel_definition_is_recovered_from_metadata(tmp_path: Path) -> None:
    p = tmp_path / "a.mcap"
    sent = make(p)
    data = bytearray(p.read_bytes())
    start = _chunk_offsets(bytes(data))[0]  # holds the channel records
    data[start + 80] ^= 0xFF
    q = tmp_path / "bad.mcap"
    q.write_bytes(bytes(data))
    res = read_recording(q)
    assert hb(res)[-350:] == sent[-350:]
    assert res.chunks_lost == 1


def test_wrong_schema_message_is_flagged_not_dropped(tmp_path: Path) -> None:
    p = tmp_path / "a.mcap"
    sink = McapSink(p, "swab")
    sink.write(SAMPLE, "swab/safety/heartbeat", heartbeat(0))
    sink.write(SAMPLE, "swab/safety/heartbeat", b'{"stamp_ns":1,"seq":1,"client":"task","speed":3}')
    sink.write(SAMPLE, "swab/safety/heartbeat", b"not json")
    sink.write(SAMPLE, "swab/safety/heartbeat", heartbeat(3))
    sink.close()
    res = read_recording(p)
    assert len(res.messages) == 4 and res.invalid == 2
    assert [m.valid for m in res.messages] == [True, False, False, True]
    assert len(res.errors) == 2 and all("Heartbeat" in e for e in res.errors)
    assert "speed" in res.errors[0]


@pytest.mark.parametrize("content", [b"", b"hello, this is a text file\n" * 100, b"\x89MCAP0", bytes(range(256)) * 40])
def test_not_an_mcap_file(tmp_path: Path, content: bytes) -> None:
    p = tmp_path / "x.mcap"
    p.write_bytes(content)
    res = read_recording(p)
    assert res.not_mcap and not res.messages
    assert "not an MCAP file" in res.errors[0]


def test_missing_file(tmp_path: Path) -> None:
    res = read_recording(tmp_path / "nope.mcap")
    assert res.not_mcap and "cannot read" in res.errors[0]


def _chunk_ends(data: bytes) -> list[int]:
    import io

    with io.BytesIO(data) as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    return sorted(ci.chunk_start_offset + ci.chunk_length for ci in summary.chunk_indexes)


def _chunk_offsets(data: bytes) -> list[int]:
    """Offsets of the chunk records, from the file's summary (chunk indexes)."""
    import io

    with io.BytesIO(data) as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    return sorted(ci.chunk_start_offset for ci in summary.chunk_indexes)
