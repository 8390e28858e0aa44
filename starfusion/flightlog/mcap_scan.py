"""Record-level MCAP reading that survives truncation and corruption.

``mcap``'s readers stop at the first bad byte (a missing footer, one bad
chunk). Flight logs are often cut short by a power loss or a killed process,
so this module walks the file record by record with ``mcap.records`` parsers
and reports instead of raising:

- the footer and summary are read first when intact (their CRC checked); the
  summary gives message counts, so messages lost elsewhere can be counted;
- the data section is then read in file order. Each chunk is decompressed and
  its CRC checked on its own: a bad chunk is reported and skipped;
- when the record framing breaks (a damaged length, a cut), reading resumes
  at the next chunk: the summary's chunk index says where it is, or, without
  a summary, a byte search for a self-consistent chunk header (its contents
  are then CRC checked, so a false match cannot inject data).

Every problem becomes a ``LogIssue``; nothing here raises on bad bytes except
``InputError`` for a file with no MCAP structure at all.
"""

from __future__ import annotations

import io
import json
import struct
import zlib
from dataclasses import dataclass, field
from typing import IO, Iterator

import numpy as np
from mcap.data_stream import ReadDataStream
from mcap.exceptions import EndOfFile
from mcap.opcode import Opcode
from mcap.records import Channel, ChunkIndex, Header, Message, Metadata, Schema, Statistics

from starfusion.errors import InputError
from starfusion.flightlog.types import IssueKind, LogIssue

MAGIC = b"\x89MCAP0\r\n"
_FOOTER_BYTES = 1 + 8 + 20  # opcode, length, summary_start, summary_offset_start, summary_crc
_RECORD_HEADER = struct.Struct("<BQ")
_CHUNK_HEAD = struct.Struct("<QQQII")  # start, end, uncompressed size, crc, compression length
_CHUNK_MIN = 8 + 8 + 8 + 4 + 4 + 8  # chunk body without compression name and records
_KNOWN_OPCODES = {int(o) for o in Opcode}
_COMPRESSIONS = (b"", b"zstd", b"lz4")
# Larger records are not believed (a damaged length would otherwise make us
# allocate it); MCAP allows more, but no flight-log record comes near this.
_MAX_RECORD_BYTES = 4 * 2**30
_RESYNC_WINDOW = 8 * 2**20

# Writers that put a CRC over their metadata records under this key.
METADATA_CRC_KEY = "starfusion.crc32"


def metadata_crc(name: str, values: dict[str, str]) -> str:
    """CRC32 of a metadata record's name and other entries (canonical JSON), as hex."""
    body = {k: v for k, v in values.items() if k != METADATA_CRC_KEY}
    return f"{zlib.crc32(json.dumps([name, body], sort_keys=True, ensure_ascii=True).encode()):08x}"


class _StrictStream(ReadDataStream):
    """ReadDataStream that refuses short reads (mcap's accepts them silently)."""

    def read(self, length: int) -> bytes:
        data = super().read(length)
        if len(data) != length:
            raise EndOfFile()
        return data


def _parse(body: bytes, reader):
    stream = _StrictStream(io.BytesIO(body))
    record = reader(stream)
    if stream.count != len(body):
        raise ValueError(f"record is {len(body)} bytes but its fields take {stream.count}")
    return record


def read_message(body: bytes | memoryview) -> Message:
    if len(body) < 22:
        raise ValueError("message record shorter than its fixed fields")
    channel_id, sequence, log_time, publish_time = struct.unpack_from("<HIQQ", body)
    # one copy into bytes: the CDR decoder needs bytes (it decodes strings from slices)
    return Message(channel_id=channel_id, sequence=sequence, log_time=log_time, publish_time=publish_time, data=bytes(body[22:]))


@dataclass(frozen=True)
class Location:
    """Where a message's bytes are: a chunk (file offset, record number inside) or a top-level record."""

    offset: int
    in_chunk: int  # -1: the message is a top-level record at ``offset``


class ChunkError(Exception):
    """A chunk whose header, decompression or CRC is bad.

    framing: the chunk's own lengths disagree with the record length, so the
    record length itself may be what is damaged and cannot be used to skip.
    """

    def __init__(self, message: str, framing: bool = False):
        super().__init__(message)
        self.framing = framing


def _chunk_compression(body: bytes | memoryview) -> tuple[int, str]:
    """Validate a chunk body's framing -> (offset of the records, compression)."""
    if len(body) < _CHUNK_MIN:
        raise ChunkError("chunk record too short", framing=True)
    _, _, usize, _, clen = _CHUNK_HEAD.unpack_from(body)
    if clen > len(body) - _CHUNK_MIN:
        raise ChunkError(f"compression name of {clen} bytes", framing=True)
    comp = bytes(body[32 : 32 + clen])
    if comp not in _COMPRESSIONS:
        raise ChunkError(f"unknown compression {comp[:16]!r}")
    (rlen,) = struct.unpack_from("<Q", body, 32 + clen)
    if rlen != len(body) - _CHUNK_MIN - clen:
        raise ChunkError(f"chunk records length {rlen} does not match the record length", framing=True)
    if usize > _MAX_RECORD_BYTES:
        raise ChunkError(f"chunk claims {usize} bytes uncompressed")
    return 40 + clen, comp.decode()


def decode_chunk(body: bytes) -> list:
    """Chunk record body -> its records (Schema, Channel, Message; others None), CRC checked."""
    start, comp = _chunk_compression(body)
    _, _, usize, crc, _ = _CHUNK_HEAD.unpack_from(body)
    payload = memoryview(body)[start:]
    try:
        if comp == "zstd":
            import zstandard

            size = zstandard.frame_content_size(payload)
            if size not in (usize, -1):
                raise ChunkError(f"zstd frame says {size} bytes, chunk says {usize}")
            data = zstandard.ZstdDecompressor().decompress(payload, max_output_size=usize)
        elif comp == "lz4":
            import lz4.frame

            data = lz4.frame.decompress(bytes(payload))
        else:
            data = payload
    except ChunkError:
        raise
    except (Exception, MemoryError) as exc:  # zstd/lz4 raise their own error types
        raise ChunkError(f"{comp} decompression failed ({exc})") from exc
    if len(data) != usize:
        raise ChunkError(f"decompressed to {len(data)} bytes, chunk says {usize}")
    if crc != 0 and zlib.crc32(data) != crc:
        raise ChunkError("CRC mismatch")
    records: list = []
    pos = 0
    view = memoryview(data)  # slices without copying (image messages are megabytes)
    try:
        while pos < len(view):
            opcode, length = _RECORD_HEADER.unpack_from(view, pos)
            rec = view[pos + 9 : pos + 9 + length]
            if len(rec) != length:
                raise ChunkError("record inside chunk runs past its end")
            if opcode == Opcode.MESSAGE:
                records.append(read_message(rec))
            elif opcode == Opcode.SCHEMA:
                records.append(_parse(bytes(rec), Schema.read))
            elif opcode == Opcode.CHANNEL:
                records.append(_parse(bytes(rec), Channel.read))
            else:
                records.append(None)
            pos += 9 + length
    except ChunkError:
        raise
    except Exception as exc:  # struct.error, UnicodeDecodeError, EndOfFile, ...
        raise ChunkError(f"bad record inside chunk ({exc})") from exc
    return records


def read_record_at(f: IO[bytes], offset: int) -> tuple[int, bytes]:
    f.seek(offset)
    head = f.read(9)
    if len(head) != 9:
        raise ChunkError(f"no record at byte {offset}")
    opcode, length = _RECORD_HEADER.unpack(head)
    if length > _MAX_RECORD_BYTES:
        raise ChunkError(f"record at byte {offset} claims {length} bytes")
    body = f.read(length)
    if len(body) != length:
        raise ChunkError(f"record at byte {offset} runs past the end of the file")
    return opcode, body


@dataclass
class _Summary:
    summary_start: int
    schemas: dict[int, Schema] = field(default_factory=dict)
    channels: dict[int, Channel] = field(default_factory=dict)
    statistics: Statistics | None = None
    chunk_offsets: list[int] = field(default_factory=list)


class McapScanner:
    """One pass over an MCAP file; ``messages()`` yields what can be read, ``issues`` says what cannot."""

    def __init__(self, f: IO[bytes], size: int, name: str):
        self.f = f
        self.size = size
        self.name = name
        self.issues: list[LogIssue] = []
        self.header: Header | None = None
        self.schemas: dict[int, Schema] = {}
        self.channels: dict[int, Channel] = {}
        self.metadata: dict[str, dict[str, str]] = {}
        self.summary: _Summary | None = None
        self.complete = False  # reached DataEnd/Footer
        self.footer_ok = False
        self.messages_read_per_channel: dict[int, int] = {}
        self.orphans: dict[int, int] = {}  # channel id -> messages whose Channel record was never read

    def _issue(self, kind: IssueKind, message: str) -> None:
        self.issues.append(LogIssue("", None, kind, message))

    # -- start and end of the file ------------------------------------------------

    def check_magic(self) -> None:
        self.f.seek(0)
        head = self.f.read(8 + 9)
        if self.size == 0:
            raise InputError(f"{self.name}: the file is empty; pass an MCAP flight log")
        if head[:8] == MAGIC:
            return
        tail_ok = False
        if self.size >= 16:
            self.f.seek(self.size - 8)
            tail_ok = self.f.read(8) == MAGIC
        header_ok = len(head) == 17 and head[8] == Opcode.HEADER and _RECORD_HEADER.unpack(head[8:])[1] < 2**20
        if tail_ok or header_ok:
            self._issue(IssueKind.DAMAGED, "the MCAP magic at the start of the file is damaged; read on regardless")
            return
        kind = _sniff(head)
        raise InputError(f"{self.name}: not an MCAP file ({kind}); pass an MCAP flight log (docs/flight_log.md)")

    def read_summary(self) -> None:
        """Footer + summary, if intact; sets ``self.summary``."""
        if self.size < 8 + _FOOTER_BYTES + 8:
            return
        self.f.seek(self.size - _FOOTER_BYTES - 8)
        tail = self.f.read(_FOOTER_BYTES + 8)
        if tail[-8:] != MAGIC:
            return  # no footer: a truncated file (reported by the data scan)
        self.footer_ok = True  # the file reaches its end magic, so it was not cut short
        opcode, length = _RECORD_HEADER.unpack_from(tail)
        if opcode != Opcode.FOOTER or length != 20:
            self._issue(IssueKind.DAMAGED, "the footer record is damaged; the summary is ignored")
            return
        summary_start, offset_start, summary_crc = struct.unpack_from("<QQI", tail, 9)
        footer_at = self.size - _FOOTER_BYTES - 8
        if summary_start == 0:
            return
        if not 8 <= summary_start <= footer_at:
            self._issue(IssueKind.DAMAGED, f"the footer points at byte {summary_start}, outside the file; the summary is ignored")
            return
        self.f.seek(summary_start)
        data = self.f.read(footer_at - summary_start)
        if summary_crc != 0:
            crc = zlib.crc32(data)
            crc = zlib.crc32(struct.pack("<BQQQ", Opcode.FOOTER, 20, summary_start, offset_start), crc)
            if crc != summary_crc:
                self._issue(IssueKind.DAMAGED, "the summary section fails its CRC; it is ignored and the whole file is scanned")
                return
        summary = _Summary(summary_start)
        pos = 0
        try:
            while pos < len(data):
                opcode, length = _RECORD_HEADER.unpack_from(data, pos)
                rec = data[pos + 9 : pos + 9 + length]
                if len(rec) != length:
                    raise ValueError("summary record runs past the footer")
                if opcode == Opcode.SCHEMA:
                    s = _parse(rec, Schema.read)
                    summary.schemas[s.id] = s
                elif opcode == Opcode.CHANNEL:
                    c = _parse(rec, Channel.read)
                    summary.channels[c.id] = c
                elif opcode == Opcode.STATISTICS:
                    summary.statistics = _parse(rec, Statistics.read)
                elif opcode == Opcode.CHUNK_INDEX:
                    summary.chunk_offsets.append(_parse(rec, ChunkIndex.read).chunk_start_offset)
                pos += 9 + length
        except Exception as exc:  # only reachable with summary_crc == 0
            self._issue(IssueKind.DAMAGED, f"the summary section cannot be parsed ({exc}); it is ignored")
            return
        summary.chunk_offsets.sort()
        self.summary = summary
        # Channels and schemas repeated in the summary stand in for ones lost in bad chunks.
        self.schemas.update(summary.schemas)
        self.channels.update(summary.channels)

    # -- the data section ------------------------------------------------------------

    def messages(self) -> Iterator[tuple[Channel, Message, Location]]:
        """Every readable message in file order (channel looked up), with where it is."""
        self.check_magic()
        self.read_summary()
        end = self.summary.summary_start if self.summary is not None else self.size
        pos: int | None = 8
        trusted = True  # False after a byte search: the found chunk is not confirmed until it decodes
        while pos is not None and pos < end:
            head = self._read_at(pos, 9)
            if len(head) < 9:
                pos, trusted = self._resync(pos, "the file ends inside a record header")
                continue
            opcode, length = _RECORD_HEADER.unpack(head)
            body_end = pos + 9 + length
            if body_end > end or length > _MAX_RECORD_BYTES:
                past = "the end of the file" if end == self.size else "the end of the data section"
                pos, trusted = self._resync(pos, f"a record at byte {pos} claims {length} bytes, past {past}")
                continue
            if not (opcode in _KNOWN_OPCODES or (opcode >= 0x80 and not self._ours)):  # 0x80+: user records, never ours
                pos, trusted = self._resync(pos, f"a record header at byte {pos} is damaged (opcode {opcode:#04x})")
                continue
            if opcode == Opcode.CHUNK:
                try:
                    records = decode_chunk(self._read_at(pos + 9, length))
                except ChunkError as exc:
                    if not trusted:  # a chance match of the byte search: keep searching
                        pos, trusted = self._resync(pos, self._bad[1] if self._bad else str(exc))
                        continue
                    if exc.framing:  # the record length may be the damaged field: do not skip by it
                        pos, trusted = self._resync(pos, f"the chunk at byte {pos} is malformed ({exc})")
                        continue
                    self._issue(IssueKind.CORRUPT, f"the chunk at byte {pos} ({length} bytes) is unreadable: {exc}; its messages are lost")
                    pos = body_end
                    continue
                if not trusted:
                    self._resumed(pos)
                    trusted = True
                yield from self._chunk_messages(records, pos)
            elif opcode in (Opcode.DATA_END, Opcode.FOOTER):
                self.complete = True
                return
            elif opcode in (Opcode.MESSAGE, Opcode.SCHEMA, Opcode.CHANNEL, Opcode.METADATA, Opcode.HEADER):
                body = self._read_at(pos + 9, length)
                try:
                    if opcode == Opcode.MESSAGE:
                        msg = read_message(body)
                        ch = self._channel_of(msg)
                        if ch is not None:
                            yield ch, msg, Location(pos, -1)
                    elif opcode == Opcode.SCHEMA:
                        sc = _parse(body, Schema.read)
                        self.schemas.setdefault(sc.id, sc)
                    elif opcode == Opcode.CHANNEL:
                        c = _parse(body, Channel.read)
                        self.channels.setdefault(c.id, c)
                    elif opcode == Opcode.METADATA:
                        self._metadata(_parse(body, Metadata.read), pos)
                    else:
                        self.header = _parse(body, Header.read)
                except Exception as exc:  # struct.error, UnicodeDecodeError, EndOfFile, ...
                    self._issue(IssueKind.CORRUPT, f"the {Opcode(opcode).name.lower()} record at byte {pos} is unreadable ({exc}); skipped")
            # indexes, statistics, attachments and unknown records carry no flight data
            pos = body_end
        if pos is None:
            return
        if self.summary is not None:
            self.complete = True
        else:
            self._lost_tail(pos, "the data section stops at a record boundary")

    _bad: tuple[int, str] | None = None  # start of an unreadable stretch and why

    @property
    def _ours(self) -> bool:
        """Written by starfusion (per the Header record), so stricter checks apply."""
        return self.header is not None and self.header.library.startswith("starfusion")

    def _read_at(self, pos: int, n: int) -> bytes:
        self.f.seek(pos)
        return self.f.read(n)

    def _channel_of(self, msg: Message) -> Channel | None:
        ch = self.channels.get(msg.channel_id)
        if ch is None:
            self.orphans[msg.channel_id] = self.orphans.get(msg.channel_id, 0) + 1
            return None
        self.messages_read_per_channel[ch.id] = self.messages_read_per_channel.get(ch.id, 0) + 1
        return ch

    def _chunk_messages(self, records: list, offset: int) -> Iterator[tuple[Channel, Message, Location]]:
        for i, rec in enumerate(records):
            if isinstance(rec, Message):
                ch = self._channel_of(rec)
                if ch is not None:
                    yield ch, rec, Location(offset, i)
            elif isinstance(rec, Schema):
                self.schemas.setdefault(rec.id, rec)
            elif isinstance(rec, Channel):
                self.channels.setdefault(rec.id, rec)

    def _metadata(self, md: Metadata, pos: int) -> None:
        values = dict(md.metadata)
        # starfusion protects each metadata record with a CRC (metadata is outside the CRC'd chunks)
        if METADATA_CRC_KEY in values or self._ours:
            if values.get(METADATA_CRC_KEY) != metadata_crc(md.name, values):
                self._issue(IssueKind.CORRUPT, f"metadata record {md.name!r} at byte {pos} fails its CRC; dropped")
                return
            del values[METADATA_CRC_KEY]
        self.metadata.setdefault(md.name, {}).update(values)

    def _resync(self, pos: int, why: str) -> tuple[int | None, bool]:
        """Where reading resumes after an unreadable record at ``pos`` -> (offset or None, trusted)."""
        if self._bad is None:
            self._bad = (pos, why)
        if self.summary is not None:
            nxt = next((o for o in self.summary.chunk_offsets if o > pos), None)
            if nxt is None:
                self._lost_tail(self.summary.summary_start, why)
                return None, True
            self._resumed(nxt)
            return nxt, True
        found = _find_chunk(self.f, pos + 1, self.size)
        if found is None:
            self._lost_tail(self.size, why)
            return None, False
        return found, False

    def _resumed(self, pos: int) -> None:
        start, why = self._bad  # type: ignore[misc]
        self._bad = None
        self._issue(IssueKind.CORRUPT, f"bytes {start}..{pos} are unreadable ({why}); reading resumed at the chunk at byte {pos}")

    def _lost_tail(self, stop: int, why: str) -> None:
        start, why = self._bad if self._bad is not None else (stop, why)
        self._bad = None
        if self.summary is not None or self.footer_ok:
            if start < stop:
                self._issue(IssueKind.CORRUPT, f"bytes {start}..{stop} are unreadable ({why}); messages there are lost")
            self.complete = True
            return
        self._issue(
            IssueKind.TRUNCATED,
            f"the file is truncated: it ends at byte {self.size} without an MCAP footer (writer interrupted?); "
            f"messages before byte {start} are read, anything after is lost ({why})",
        )

    def finish(self) -> None:
        """Issues that need the whole pass: orphaned messages, counts short of the summary's."""
        if self.complete and not self.footer_ok and self.summary is None:
            self._issue(
                IssueKind.DAMAGED,
                f"the file ends at byte {self.size} without its summary and footer (writer interrupted while "
                "finishing?); the data section is complete, so nothing is lost",
            )
        for cid, n in sorted(self.orphans.items()):
            self._issue(IssueKind.LOST, f"{n} messages on channel id {cid} are lost: its channel record was in an unreadable part")
        stats = self.summary.statistics if self.summary is not None else None
        if stats is None:
            return
        for cid, expected in sorted(stats.channel_message_counts.items()):
            got = self.messages_read_per_channel.get(cid, 0)
            if got < expected:
                ch = self.channels.get(cid)
                topic = ch.topic if ch is not None else f"channel id {cid}"
                self.issues.append(
                    LogIssue(topic, None, IssueKind.LOST, f"the file's summary counts {expected} messages, {got} could be read; {expected - got} lost")
                )


def _find_chunk(f: IO[bytes], start: int, size: int) -> int | None:
    """First offset >= start holding a self-consistent chunk record header, or None.

    Checks: opcode, record length within the file, a known compression name,
    and the records length agreeing with the record length. The caller then
    CRC-checks the chunk, so a chance match in other bytes is harmless.
    """
    need = 9 + _CHUNK_MIN + 4  # header through a 4-byte compression name
    pos = start
    while pos <= size - 9 - _CHUNK_MIN:
        f.seek(pos)
        buf = f.read(_RESYNC_WINDOW + need)
        a = np.frombuffer(buf, np.uint8)
        n = len(a) - need + 1
        if n <= 0:
            n = len(a) - (9 + _CHUNK_MIN) + 1  # near the end: only uncompressed chunks fit
            if n <= 0:
                return None
        cand = np.flatnonzero(a[:n] == Opcode.CHUNK)
        if cand.size:
            length = _gather_u(a, cand + 1, 8)
            clen = _gather_u(a, cand + 9 + 28, 4)
            ok = (length >= _CHUNK_MIN) & (length <= _MAX_RECORD_BYTES) & np.isin(clen, (0, 3, 4))
            ok &= (pos + cand + 9 + length) <= size
            ok &= cand + 9 + _CHUNK_MIN + clen <= len(a)
            for c in cand[ok]:
                c = int(c)
                clen_c = int(clen[np.searchsorted(cand, c)])
                comp = bytes(a[c + 41 : c + 41 + clen_c])
                if comp not in _COMPRESSIONS:
                    continue
                (rlen,) = struct.unpack_from("<Q", buf, c + 41 + clen_c)
                (usize,) = struct.unpack_from("<Q", buf, c + 9 + 16)
                if rlen == int(length[np.searchsorted(cand, c)]) - _CHUNK_MIN - clen_c and usize <= _MAX_RECORD_BYTES:
                    return pos + c
        pos += _RESYNC_WINDOW
    return None


def _gather_u(a: np.ndarray, at: np.ndarray, width: int) -> np.ndarray:
    """Little-endian unsigned ints of ``width`` bytes at each offset in ``at`` (clipped at the end)."""
    idx = np.minimum(at[:, None] + np.arange(width), len(a) - 1)
    raw = np.ascontiguousarray(a[idx])
    return raw.view("<u8" if width == 8 else "<u4").ravel().astype(np.int64)


def _sniff(head: bytes) -> str:
    if head.startswith(b"\x89PNG"):
        return "it is a PNG image"
    if head.startswith(b"SQLite format 3"):
        return "it is an SQLite database, e.g. a rosbag2 .db3 bag; convert it with `ros2 bag convert` to MCAP"
    if head.startswith(b"#ROSBAG"):
        return "it is a ROS 1 bag; convert it to MCAP (e.g. `mcap convert`)"
    if head.startswith(b"SIMPLE  ="):
        return "it is a FITS image"
    return f"it starts with {head[:8]!r} instead of the MCAP magic"
