"""Patient pseudonyms: a keyed hash of the patient id, so recordings and logs never carry the id itself.

`ref(patient_id)` is "p-" + the first 16 hex digits (64 bits) of HMAC-SHA256(key, patient id as UTF-8).
The same id under the same key always gives the same ref, so one patient's runs can be linked through the
ledger; without the key a ref cannot be computed from an id, so it cannot be tried against a list of ids.
Collisions: two different patients share a ref with probability about n^2 / 2^65 for n patients (birthday
bound): 3e-8 for a million, 3e-4 for a hundred million. The ledger keeps the id next to the ref, so a
collision can never mix up two patients' rows; it only makes two recordings look like one patient's.

The key (32 random bytes) is made on first use at `DEFAULT_KEY`, owner-only from its creation. Only the
task runner reads it. Losing it (or replacing it) breaks the link between old refs and patients; see
docs/privacy.md.
"""

from __future__ import annotations

import contextlib
import hashlib
import hmac
import logging
import os
import stat
from pathlib import Path

log = logging.getLogger(__name__)

ROOT = Path(__file__).resolve().parents[2]
DEFAULT_KEY = ROOT / ".swab/secrets/pseudonym.key"
KEY_BYTES = 32
REF_HEX = 16
REF_PATTERN = rf"^p-[0-9a-f]{{{REF_HEX}}}$"


class PseudonymKeyError(ValueError):
    """The key file is missing its bytes, too short, or not a file: the message names it."""


class Pseudonymizer:
    def __init__(self, key: bytes) -> None:
        if len(key) < KEY_BYTES:
            raise PseudonymKeyError(f"pseudonym key: {len(key)} bytes, at least {KEY_BYTES} needed")
        self._key = bytes(key)

    def ref(self, patient_id: str) -> str:
        """The patient's pseudonym: "p-" + 16 lower-case hex digits."""
        digest = hmac.new(self._key, patient_id.encode("utf-8"), hashlib.sha256).hexdigest()
        return "p-" + digest[:REF_HEX]

    def __repr__(self) -> str:  # never the key, not even in a traceback's locals
        return "Pseudonymizer(<key>)"


def key_path(configured: str) -> Path:
    """The key file a config names; a relative path is under the project root (not the working directory:
    a key made somewhere else by accident would silently start a second set of refs)."""
    p = Path(configured).expanduser()
    return p if p.is_absolute() else ROOT / p


def load_or_create(path: str | Path = DEFAULT_KEY) -> Pseudonymizer:
    """The pseudonymizer of the key at `path`, making the key (and its folder, 0700) when there is none."""
    path = Path(path)
    if not path.exists():
        _create(path)
    try:
        st = path.stat()
        if not stat.S_ISREG(st.st_mode):
            raise PseudonymKeyError(f"pseudonym key {path} is not a regular file")
        key = path.read_bytes()
    except OSError as exc:
        raise PseudonymKeyError(f"pseudonym key {path} cannot be read: {exc}") from exc
    if len(key) != KEY_BYTES:
        raise PseudonymKeyError(
            f"pseudonym key {path} is broken: {len(key)} bytes, expected {KEY_BYTES} random bytes. Restore it "
            "from the backup; deleting it makes a new key, and earlier runs' refs no longer match their patients")
    if st.st_mode & 0o077:
        log.warning("pseudonym key %s is readable by others (mode %o): chmod 600 it", path, st.st_mode & 0o777)
    return Pseudonymizer(key)


def _create(path: Path) -> None:
    """Write a fresh key without ever exposing it: the folder 0700, the bytes into an 0600 temporary file,
    then linked into place (fails if another process made the key meanwhile: that one is kept)."""
    for d in reversed([path.parent, *path.parent.parents]):
        if not d.exists():
            with contextlib.suppress(FileExistsError):  # another process made it meanwhile
                os.mkdir(d, 0o700)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.{os.urandom(4).hex()}")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(os.urandom(KEY_BYTES))
            f.flush()
            os.fsync(f.fileno())
        try:
            os.link(tmp, path)
        except FileExistsError:
            return  # another process made the key meanwhile: that one counts
        log.warning("made a new patient pseudonym key at %s: back it up (docs/privacy.md)", path)
    finally:
        tmp.unlink(missing_ok=True)
