"""MAVLink2 signing on the bridge's side: the key, the check of received signatures with its replay
rule, and the last timestamps kept across restarts.

Replay rule (sitl_fake/signing.py applies the same one; tests/test_signing.py runs both on one
table). A stream is (link, link id, sysid, compid): the link is the bridge's connection string, since
a vehicle may send the same signed bytes to two ports. A correctly signed frame is accepted when

- its stream was seen before and its timestamp is newer than the stream's last (an equal one is a
  replay), or
- its stream is new and its timestamp is at most NEW_STREAM_SLACK (60 s) behind the reference: the
  newest timestamp accepted from any stream, or the local signing clock when there is one (live
  links), whichever is later. A replay of a recording has no clock: its frames are old.

Only accepted frames move the timestamps, so a forged frame cannot lock the genuine sender out.
"""
from __future__ import annotations

import hashlib
import json
import logging
import os
import tempfile
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path

log = logging.getLogger(__name__)

SIGNING_EPOCH_UNIX = 1420070400  # signing timestamps: 10 µs units since 2015-01-01
NEW_STREAM_SLACK = 60 * 100_000  # a new stream may lag the reference by 1 minute (the MAVLink spec's)
SIGNED, BAD, REPLAYED = "signed", "bad", "replayed"
STATE_FILE = "signing-state.json"  # the last timestamps, next to the logs

Stream = tuple[str, int, int, int]  # link, link id, sysid, compid


def signing_now() -> int:
    """The wall clock in signing units (10 µs since 2015-01-01)."""
    return int((time.time() - SIGNING_EPOCH_UNIX) * 100_000)


def parse_signing_key(text: str) -> bytes:
    """A 32-byte key from 64 hex digits, else from a passphrase (SHA-256, as MAVProxy does)."""
    text = text.strip()
    if not text:
        raise ValueError("empty signing key")
    if len(text) == 64:
        try:
            return bytes.fromhex(text)
        except ValueError:
            pass
    return hashlib.sha256(text.encode()).digest()


class SignatureCheck:
    """Checks signed frames against one key and the replay rule above; shared by a bridge's parsers."""

    def __init__(self, key: bytes, clock: Callable[[], int] | None = None):
        if len(key) != 32:
            raise ValueError("a signing key must be 32 bytes")
        self.key = key
        self.clock = clock  # signing_now on live links; None for a recording
        self.streams: dict[Stream, int] = {}  # last accepted timestamp per stream
        self.newest = 0  # newest timestamp accepted from any stream

    def check(self, link: str, frame: bytes, sysid: int, compid: int) -> str:
        """SIGNED, BAD (wrong signature) or REPLAYED (old for its stream, or a stale new stream) for one
        whole signed MAVLink2 frame."""
        if hashlib.sha256(self.key + frame[:-6]).digest()[:6] != frame[-6:]:
            return BAD
        stamp = int.from_bytes(frame[-12:-6], "little")
        stream = (link, frame[-13], sysid, compid)
        last = self.streams.get(stream)
        if last is not None:
            if stamp <= last:
                return REPLAYED
        else:
            reference = max(self.newest, self.clock() if self.clock is not None else 0)
            if stamp < reference - NEW_STREAM_SLACK:
                return REPLAYED
        self.streams[stream] = stamp
        if stamp > self.newest:
            self.newest = stamp
        return SIGNED


# ---------------------------------------------------------------- timestamps across restarts

def _key_id(key: bytes) -> str:
    """Names the key in the state file without giving it away."""
    return hashlib.sha256(b"bridge signing state\0" + key).hexdigest()[:16]


def save_timestamps(check: SignatureCheck, path: Path) -> None:
    """Write the last timestamps atomically (a temporary file in the same folder, then a rename).
    Streams more than NEW_STREAM_SLACK behind the newest are left out: with `newest` kept, a frame of
    theirs would be a stale new stream anyway, so the file stays small across runs."""
    path = Path(path)
    streams = check.streams.copy()  # one C call: safe while the ingest thread adds streams
    newest = check.newest
    doc = {"key_id": _key_id(check.key), "newest": newest,
           "streams": [[*stream, stamp] for stream, stamp in streams.items() if stamp >= newest - NEW_STREAM_SLACK]}
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.")
    try:
        with os.fdopen(fd, "w") as f:
            json.dump(doc, f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        os.unlink(tmp)
        raise


def load_timestamps(check: SignatureCheck, path: Path) -> int:
    """Take the last timestamps from a state file written with the same key; returns the streams
    loaded. A missing, damaged or other key's file loads nothing (a warning unless missing)."""
    try:
        doc = json.loads(Path(path).read_text())
        if doc.get("key_id") != _key_id(check.key):
            log.warning("%s: signing state of another key, not used", path)
            return 0
        streams = {(str(s[0]), int(s[1]), int(s[2]), int(s[3])): int(s[4]) for s in doc["streams"]}
        newest = int(doc["newest"])
    except FileNotFoundError:
        return 0
    except (OSError, ValueError, KeyError, TypeError, IndexError, AttributeError) as err:
        log.warning("%s: signing state unreadable (%s), starting without it", path, err)
        return 0
    for stream, stamp in streams.items():
        check.streams[stream] = max(stamp, check.streams.get(stream, 0))
    check.newest = max(check.newest, newest)
    return len(streams)


@contextmanager
def keep_timestamps(check: SignatureCheck | None, path: Path, every_s: float = 5.0) -> Iterator[None]:
    """Load the state file, save it every `every_s` from a thread and at the end (also on errors)."""
    if check is None:
        yield
        return
    loaded = load_timestamps(check, path)
    if loaded:
        log.info("%s: last signing timestamps of %d streams loaded", path, loaded)
    stop = threading.Event()

    def save() -> None:
        try:
            save_timestamps(check, path)
        except OSError as err:
            log.warning("%s: cannot save the signing state (%s)", path, err.strerror or err)

    def loop() -> None:
        while not stop.wait(every_s):
            save()

    saver = threading.Thread(target=loop, name="signing-state", daemon=True)
    saver.start()
    try:
        yield
    finally:
        stop.set()
        saver.join()
        save()
