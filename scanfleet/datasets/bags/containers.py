"""Opening bags: rosbags' AnyReader, or a sequential scan of a damaged ROS1 .bag, mcap or sqlite3 file up to the fault."""

from __future__ import annotations

import io
import logging
import shutil
import sqlite3
import struct
import tempfile
from collections.abc import Iterable, Iterator
from pathlib import Path


from scanfleet.errors import InputError

log = logging.getLogger(__name__)

def _default_typestore(path: Path, name: str):
    from rosbags.typesys import Stores, get_typestore

    if name == "auto":
        name = "ros1_noetic" if path.suffix == ".bag" or path.name.endswith(".bag.active") else "ros2_humble"
    return get_typestore(Stores.ROS1_NOETIC if name == "ros1_noetic" else Stores.ROS2_HUMBLE)


def _normalize_msgtype(name: str) -> str:
    parts = name.split("/")
    return f"{parts[0]}/msg/{parts[1]}" if len(parts) == 2 else name


class _ScanError(Exception):
    """The file is not a bag of the expected kind at all."""


def _truncated_sqlite(path: Path) -> str | None:
    """A reason when a ROS2 bag's sqlite3 file is shorter than its header's page size x page count, else None."""
    files = [path] if path.suffix == ".db3" else sorted(path.glob("*.db3")) if path.is_dir() else []
    for db in files:
        try:
            with db.open("rb") as f:
                header = f.read(100)
        except OSError:
            continue
        if len(header) < 100 or not header.startswith(b"SQLite format 3\x00"):
            continue
        page_size = int.from_bytes(header[16:18], "big") or 65536
        if page_size == 1:
            page_size = 65536
        pages = int.from_bytes(header[28:32], "big")
        expected = page_size * pages
        actual = db.stat().st_size
        if pages and actual < expected:
            return f"{db.name} is {actual} bytes but its header says {expected} (truncated)"
    return None


class _BagStream:
    """One open bag: its topics, a typestore, and raw messages of chosen topics in time order."""

    def __init__(self, path: Path, default_typestore: str = "auto") -> None:
        from rosbags.highlevel import AnyReader

        self.path = path
        self.fault: str | None = None
        self.salvage_reason: str | None = None
        self._reader = None
        self._default = _default_typestore(path, default_typestore)
        self.is_ros1 = path.suffix == ".bag" or path.name.endswith(".bag.active")
        if not path.exists():
            raise InputError(f"bag {path} does not exist; pass a ROS1 .bag file or a ROS2 bag folder")
        try:
            reader = AnyReader([path], default_typestore=self._default)
            reader.open()
        except Exception as err:  # AnyReaderError, ReaderError, sqlite/yaml/struct errors of damaged files
            self.salvage_reason = f"{type(err).__name__}: {err}"
            self._open_salvage()
            return
        short = _truncated_sqlite(path)
        if short:  # sqlite reads a file cut inside its last page as complete, the missing bytes as zeros
            reader.close()
            self.salvage_reason = short
            self._open_salvage()
            return
        self._reader = reader
        self.is_ros1 = not reader.is2
        self.typestore = reader.typestore
        self.topics = {name: info.msgtype for name, info in reader.topics.items()}

    # -- salvage ----------------------------------------------------------------------------
    def _scanner_kind(self) -> tuple[str, Path]:
        p = self.path
        if p.is_file():
            with p.open("rb") as f:
                head = f.read(16)
            if head.startswith(b"#ROSBAG V2.0"):
                return "ros1", p
            if head.startswith(b"\x89MCAP"):
                return "mcap", p
            if head.startswith(b"SQLite format 3"):
                return "sqlite", p
            raise _ScanError(f"{p} is neither a ROS1 bag, an mcap file nor an sqlite3 file")
        for pattern, kind in (("*.mcap", "mcap"), ("*.db3", "sqlite")):
            files = sorted(p.glob(pattern))
            if files:
                if len(files) > 1:
                    log.warning("damaged bag %s has %d storage files; salvaging only %s", p, len(files), files[0].name)
                return kind, files[0]
        raise _ScanError(f"{p} holds no .mcap or .db3 storage file")

    def _open_salvage(self) -> None:
        try:
            kind, file = self._scanner_kind()
        except _ScanError as err:
            raise InputError(f"cannot read bag {self.path} ({self.salvage_reason}); {err}. Pass a ROS1 .bag file or a "
                             "ROS2 bag folder (metadata.yaml + .db3 or .mcap)") from None
        self._kind, self._file = kind, file
        self.is_ros1 = kind == "ros1"
        connections: dict[int, tuple[str, str, str, str]] = {}
        try:
            for event in self._scan(want=None, meta_only=True):
                if event[0] == "conn":
                    connections[event[1]] = event[2:]
        except _ScanError as err:
            raise InputError(f"cannot read bag {self.path} ({self.salvage_reason}); {err}") from None
        except Exception as err:  # damage inside the file: keep the topics found before it
            log.debug("scan of damaged bag %s stopped: %s", self.path, err)
        if not connections:
            raise InputError(f"bag {self.path} is damaged ({self.salvage_reason}) and no topic could be recovered from it; "
                             "re-record it, or repair it (`rosbag reindex` for ROS1, `ros2 bag reindex` for ROS2)")
        self._connections = connections
        self.topics = {topic: msgtype for topic, msgtype, _, _ in connections.values()}
        self.typestore = self._salvage_typestore(connections.values())
        log.debug("bag %s could not be opened normally (%s); reading it sequentially", self.path, self.salvage_reason)

    def _salvage_typestore(self, connections: Iterable[tuple[str, str, str, str]]):
        from rosbags.typesys import get_types_from_idl, get_types_from_msg

        store = self._default
        for _, msgtype, fmt, definition in connections:
            if msgtype in store.types or not definition:
                continue
            try:
                store.register(get_types_from_idl(definition) if fmt == "idl" else get_types_from_msg(definition, msgtype))
            except Exception as err:
                log.warning("message type %s of damaged bag %s could not be registered: %s", msgtype, self.path, err)
        return store

    def _scan(self, want: set[int] | None, meta_only: bool = False) -> Iterator[tuple]:
        scanner = {"ros1": _scan_ros1, "mcap": _scan_mcap, "sqlite": _scan_sqlite}[self._kind]
        yield from scanner(self._file, want, meta_only, self)

    # -- reading ----------------------------------------------------------------------------
    def deserialize(self, data: bytes, msgtype: str):
        """Deserialize a raw message with the bag's typestore."""
        if self.is_ros1:
            return self.typestore.deserialize_ros1(data, msgtype)
        return self.typestore.deserialize_cdr(data, msgtype)

    def messages(self, topics: Iterable[str]) -> Iterator[tuple[str, str, int, bytes]]:
        """(topic, msgtype, bag time ns, raw data) of the given topics in bag order; stops at damage (self.fault)."""
        topics = set(topics)
        try:
            if self._reader is not None:
                conns = [c for c in self._reader.connections if c.topic in topics]
                for conn, time_ns, data in self._reader.messages(connections=conns):
                    yield conn.topic, conn.msgtype, time_ns, data
            else:
                ids = {cid for cid, (topic, *_rest) in self._connections.items() if topic in topics}
                for event in self._scan(want=ids):
                    if event[0] == "msg":
                        topic, msgtype = self._connections[event[1]][:2]
                        yield topic, msgtype, event[2], event[3]
        except GeneratorExit:
            raise
        except Exception as err:
            self.fault = f"bag {self.path} is damaged ({type(err).__name__}: {err}); reading stopped there, the messages before it are kept"

    def close(self) -> None:
        """Close the underlying reader."""
        if self._reader is not None:
            try:
                self._reader.close()
            except Exception:  # already closed
                pass
            self._reader = None


def _read_exact(f, size: int) -> bytes | None:
    data = f.read(size)
    return data if len(data) == size else None


def _ros1_fields(blob: bytes) -> dict[str, bytes]:
    fields, pos = {}, 0
    while pos + 4 <= len(blob):
        (size,) = struct.unpack_from("<I", blob, pos)
        pos += 4
        name, _, value = blob[pos : pos + size].partition(b"=")
        fields[name.decode(errors="replace")] = value
        pos += size
    return fields


def _ros1_records(buf, stream: _BagStream) -> Iterator[tuple[dict[str, bytes], bytes]]:
    """(header fields, data) records from a file-like object; stops at the first incomplete record."""
    while True:
        raw = buf.read(4)
        if not raw:
            return
        if len(raw) < 4:
            stream.fault = f"bag {stream.path} ends inside a record (truncated); the messages before it are kept"
            return
        (hlen,) = struct.unpack("<I", raw)
        header = _read_exact(buf, hlen)
        dlen_raw = _read_exact(buf, 4) if header is not None else None
        if header is None or dlen_raw is None:
            stream.fault = f"bag {stream.path} ends inside a record (truncated); the messages before it are kept"
            return
        (dlen,) = struct.unpack("<I", dlen_raw)
        data = buf.read(dlen)
        fields = _ros1_fields(header)
        if len(data) < dlen:
            stream.fault = f"bag {stream.path} ends inside a record (truncated); the messages before it are kept"
            if fields.get("op") == b"\x05" and fields.get("compression", b"none") == b"none":
                yield fields, data  # a partial uncompressed chunk: its complete records are usable
            return
        yield fields, data


def _scan_ros1(path: Path, want: set[int] | None, meta_only: bool, stream: _BagStream) -> Iterator[tuple]:
    """Sequential scan of a ROS1 bag without relying on its index: ('conn', id, topic, type, fmt, def) and ('msg', id, t, data)."""
    import bz2

    with path.open("rb") as f:
        if f.readline() != b"#ROSBAG V2.0\n":
            raise _ScanError(f"{path} is not a ROS1 v2.0 bag (file magic is invalid)")
        for fields, data in _ros1_records(f, stream):
            op = fields.get("op", b"\x00")[:1]
            if op != b"\x05":
                continue
            compression = fields.get("compression", b"none").decode()
            try:
                if compression == "bz2":
                    data = bz2.decompress(data)
                elif compression == "lz4":
                    import lz4.frame

                    data = lz4.frame.decompress(data)
            except Exception as err:
                stream.fault = f"bag {path}: a {compression} chunk could not be decompressed ({err}); reading stopped there"
                return
            sub = io.BytesIO(data)
            for rfields, rdata in _ros1_records(sub, stream):
                rop = rfields.get("op", b"\x00")[:1]
                if rop == b"\x07":
                    conn = struct.unpack("<I", rfields["conn"])[0]
                    info = _ros1_fields(rdata)
                    topic = rfields.get("topic", b"").decode()
                    yield ("conn", conn, topic if topic.startswith("/") else f"/{topic}", _normalize_msgtype(info.get("type", b"").decode()),
                           "msg", info.get("message_definition", b"").decode())
                elif rop == b"\x02" and not meta_only:
                    conn = struct.unpack("<I", rfields["conn"])[0]
                    if want is None or conn in want:
                        sec, nsec = struct.unpack("<II", rfields["time"])
                        yield ("msg", conn, sec * 1_000_000_000 + nsec, rdata)


def _scan_mcap(path: Path, want: set[int] | None, meta_only: bool, stream: _BagStream) -> Iterator[tuple]:
    """Sequential scan of an mcap file up to its end or first damage."""
    schemas: dict[int, tuple[str, str, str]] = {}

    def records(buf: bytes, top: bool) -> Iterator[tuple]:
        pos, n = 0, len(buf)
        while pos < n:
            if pos + 9 > n:
                stream.fault = f"bag {path} ends inside a record (truncated); the messages before it are kept"
                return
            op = buf[pos]
            (length,) = struct.unpack_from("<Q", buf, pos + 1)
            body = buf[pos + 9 : pos + 9 + length]
            pos += 9 + length
            complete = len(body) == length
            if op == 0x06:  # chunk
                if len(body) < 32:
                    stream.fault = f"bag {path} ends inside a chunk (truncated); the messages before it are kept"
                    return
                _, _, usize, _ = struct.unpack_from("<QQQI", body, 0)
                (clen,) = struct.unpack_from("<I", body, 28)
                compression = body[32 : 32 + clen].decode()
                (rlen,) = struct.unpack_from("<Q", body, 32 + clen)
                payload = body[40 + clen : 40 + clen + rlen]
                if compression:
                    if not complete or len(payload) < rlen:
                        stream.fault = f"bag {path} ends inside a compressed chunk (truncated); the messages before it are kept"
                        return
                    payload = _mcap_decompress(payload, compression, usize)
                yield from records(payload, False)
                if not complete:
                    stream.fault = f"bag {path} ends inside a chunk (truncated); the messages before it are kept"
                    return
                continue
            if not complete:
                stream.fault = f"bag {path} ends inside a record (truncated); the messages before it are kept"
                return
            if op == 0x03:
                (sid,) = struct.unpack_from("<H", body, 0)
                name, p = _mcap_string(body, 2)
                enc, p = _mcap_string(body, p)
                data, _ = _mcap_string(body, p)
                schemas[sid] = (name, enc, data)
            elif op == 0x04:
                cid, sid = struct.unpack_from("<HH", body, 0)
                topic, _ = _mcap_string(body, 4)
                topic = topic if topic.startswith("/") else f"/{topic}"
                name, enc, data = schemas.get(sid, ("", "", ""))
                yield ("conn", cid, topic, name, "idl" if "idl" in enc else "msg", data)
            elif op == 0x05 and not meta_only:
                cid, _, log_time, _ = struct.unpack_from("<HIQQ", body, 0)
                if want is None or cid in want:
                    yield ("msg", cid, log_time, body[22:])
            elif op == 0x02 and top:  # footer
                return

    with path.open("rb") as f:
        if f.read(8) != b"\x89MCAP0\r\n":
            raise _ScanError(f"{path} is not an mcap file (magic is invalid)")
        content = f.read()
    yield from records(content, True)


def _mcap_string(buf: bytes, pos: int) -> tuple[str, int]:
    (n,) = struct.unpack_from("<I", buf, pos)
    return buf[pos + 4 : pos + 4 + n].decode(errors="replace"), pos + 4 + n


def _mcap_decompress(data: bytes, compression: str, size: int) -> bytes:
    if compression == "lz4":
        import lz4.frame

        return lz4.frame.decompress(data)
    if compression == "zstd":
        try:
            from compression import zstd  # Python 3.14
        except ImportError:
            from backports import zstd
        return zstd.decompress(data)
    raise _ScanError(f"unsupported mcap chunk compression {compression!r}")


def _scan_sqlite(path: Path, want: set[int] | None, meta_only: bool, stream: _BagStream) -> Iterator[tuple]:
    """Read a damaged rosbag2 sqlite3 file: a copy padded to its declared size, read row by row up to the damage.

    When the file was short (truncated), the last message read of each topic is dropped: its
    final page may be missing and read as zeros.
    """
    with path.open("rb") as f:
        header = f.read(100)
    if not header.startswith(b"SQLite format 3"):
        raise _ScanError(f"{path} is not an sqlite3 file")
    page_size = struct.unpack(">H", header[16:18])[0]
    page_size = 65536 if page_size == 1 else page_size
    declared = page_size * struct.unpack(">I", header[28:32])[0]
    size = path.stat().st_size
    with tempfile.TemporaryDirectory(prefix="scanfleet-salvage-") as tmp:
        copy = Path(tmp) / path.name
        shutil.copyfile(path, copy)
        padded = declared > size
        if padded:
            with copy.open("r+b") as f:
                f.truncate(declared)
        con = sqlite3.connect(f"file:{copy}?mode=ro", uri=True)
        try:
            try:
                topics = con.execute("SELECT id, name, type FROM topics").fetchall()
            except sqlite3.DatabaseError as err:
                raise _ScanError(f"its topics table is unreadable ({err})") from None
            for tid, name, typ in topics:
                yield ("conn", int(tid), str(name), str(typ), "msg", "")
            if meta_only:
                return
            held: dict[int, tuple] = {}
            try:
                for tid, ts, data in con.execute("SELECT topic_id, timestamp, data FROM messages"):
                    if want is not None and tid not in want:
                        continue
                    if padded:
                        prev, held[tid] = held.get(tid), ("msg", int(tid), int(ts), bytes(data))
                        if prev is not None:
                            yield prev
                    else:
                        yield ("msg", int(tid), int(ts), bytes(data))
                if padded:
                    stream.fault = f"bag {path} is truncated; the last message of each topic was dropped, the messages before it are kept"
            except sqlite3.DatabaseError as err:
                stream.fault = f"bag {path} is damaged ({err}); the last message of each topic read was dropped, the messages before it are kept"
        finally:
            con.close()
