"""Patient pseudonyms: the keyed hash, the key file (made owner-only, broken ones named), the recorder's redaction."""

from __future__ import annotations

import hashlib
import hmac
import logging
import os
import re
import stat
import subprocess
import sys
from pathlib import Path

import msgspec
import pytest

from services.common.messages import decode, encode
from services.common.pseudonym import (
    KEY_BYTES,
    REF_PATTERN,
    ROOT,
    Pseudonymizer,
    PseudonymKeyError,
    key_path,
    load_or_create,
)
from services.interfaces.task import REDACTED, Abort, Start, TaskCommand, TaskState, TaskStateName, redact_command

KEY = bytes(range(32))


def test_ref_is_p_and_16_hex_of_the_hmac_sha256() -> None:
    p = Pseudonymizer(KEY)
    want = "p-" + hmac.new(KEY, b"P-17", hashlib.sha256).hexdigest()[:16]
    assert p.ref("P-17") == want and re.fullmatch(REF_PATTERN, want)
    assert p.ref("P-17") == Pseudonymizer(KEY).ref("P-17")  # stable: one patient's runs link up
    assert p.ref("P-18") != want and p.ref("p-17") != want  # the id exactly as entered
    assert Pseudonymizer(bytes(32)).ref("P-17") != want  # another key, another ref
    assert "P-17" not in want and KEY.hex() not in repr(p)


def test_ref_fits_the_bus_type_and_a_malformed_ref_is_refused() -> None:
    ref = Pseudonymizer(KEY).ref("P-17")
    st = TaskState(stamp_ns=1, seq=0, state=TaskStateName.IDLE, step=0, n_steps=10, progress=0.0, patient_ref=ref)
    assert decode(encode(st), TaskState).patient_ref == ref
    for bad in ("P-17", "p-" + "0" * 15, "p-" + "G" * 16, ref + "0"):
        raw = encode(st).replace(ref.encode(), bad.encode())
        with pytest.raises(Exception, match="patient_ref"):
            decode(raw, TaskState)


def test_a_short_key_is_refused() -> None:
    with pytest.raises(PseudonymKeyError, match="at least 32"):
        Pseudonymizer(b"short")


def test_load_or_create_makes_an_owner_only_key_once(tmp_path: Path, caplog) -> None:
    path = tmp_path / "a" / "secrets" / "pseudonym.key"
    with caplog.at_level(logging.WARNING):
        p1 = load_or_create(path)
    assert "made a new patient pseudonym key" in caplog.text
    assert stat.S_IMODE(path.stat().st_mode) == 0o600
    assert stat.S_IMODE(path.parent.stat().st_mode) == stat.S_IMODE(path.parent.parent.stat().st_mode) == 0o700
    key = path.read_bytes()
    assert len(key) == KEY_BYTES and key != bytes(KEY_BYTES)
    assert list(path.parent.iterdir()) == [path]  # the temporary file is gone
    p2 = load_or_create(path)
    assert path.read_bytes() == key and p1.ref("P-17") == p2.ref("P-17") == Pseudonymizer(key).ref("P-17")


def test_the_key_is_never_readable_by_others_even_while_it_is_written(tmp_path: Path) -> None:
    """Under a permissive umask the file and the folder are still owner-only from their creation."""
    path = tmp_path / "s" / "pseudonym.key"
    code = ("import os, sys; os.umask(0); from services.common.pseudonym import load_or_create;"
            " load_or_create(sys.argv[1])")
    subprocess.run([sys.executable, "-c", code, str(path)], check=True, cwd=ROOT)
    assert stat.S_IMODE(path.stat().st_mode) == 0o600 and stat.S_IMODE(path.parent.stat().st_mode) == 0o700


@pytest.mark.parametrize("content", [b"", b"x" * 16, b"x" * 33])
def test_a_broken_key_file_is_named_and_never_replaced(tmp_path: Path, content: bytes) -> None:
    path = tmp_path / "pseudonym.key"
    path.write_bytes(content)
    with pytest.raises(PseudonymKeyError, match=rf"{re.escape(str(path))} is broken: {len(content)} bytes"):
        load_or_create(path)
    assert path.read_bytes() == content  # a new key would silently unlink every earlier ref


def test_a_key_path_that_is_a_folder_is_named(tmp_path: Path) -> None:
    (tmp_path / "k").mkdir()
    with pytest.raises(PseudonymKeyError, match="not a regular file"):
        load_or_create(tmp_path / "k")


def test_a_key_readable_by_others_is_used_with_a_warning(tmp_path: Path, caplog) -> None:
    path = tmp_path / "pseudonym.key"
    path.write_bytes(KEY)
    os.chmod(path, 0o644)
    with caplog.at_level(logging.WARNING):
        assert load_or_create(path).ref("x") == Pseudonymizer(KEY).ref("x")
    assert "readable by others" in caplog.text and str(path) in caplog.text


def test_a_relative_key_path_is_under_the_project_root() -> None:
    assert key_path(".swab/secrets/pseudonym.key") == ROOT / ".swab/secrets/pseudonym.key"
    assert key_path("/etc/swab/k") == Path("/etc/swab/k")


def test_redact_command_replaces_the_patient_id_of_a_start_only() -> None:
    start = encode(Start(id="s", stamp_ns=1, seq=0, sample_id="S1", patient_id="P-SECRET"))
    red = redact_command(start)
    assert b"P-SECRET" not in red
    cmd = msgspec.json.decode(red, type=TaskCommand)
    assert isinstance(cmd, Start) and cmd.patient_id == REDACTED and cmd.sample_id == "S1" and cmd.id == "s"
    abort = encode(Abort(id="a", stamp_ns=1, seq=0, reason="patient coughed"))
    assert redact_command(abort) is abort
    # An escaped key is the same field to the decoder; an unknown field does not save the id either.
    escaped = b'{"cmd":"start","id":"s","stamp_ns":1,"seq":0,"sample_id":"S","patient\\u005fid":"P-SECRET","x":1}'
    assert b"P-SECRET" not in redact_command(escaped)
    for other in (b"not json", b"[1, 2]", b'"patient_id"'):
        assert redact_command(other) == other
