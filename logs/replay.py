"""Offline replay of an MCAP recording: re-run the planner on the recorded inputs, compare every decision.

The file is read in file order (no index needed; :class:`McapWalk`), so a recording whose writer crashed (no
summary, or a torn last chunk) is replayed up to the last whole chunk, and the report says where reading
stopped. A corrupt chunk (its CRC or decompression fails) is skipped and reading goes on with the next one
(found from the chunk index when the summary is intact, else by scanning forward); the report lists every
skipped part (``lost``), and decisions whose records were all in intact chunks still replay.

Inputs per decision (see :mod:`vbm.logs.recorder`): ``/vbm/plan_inputs`` (robot pose, scene, the given target,
planner, workspace; a recording made before targets has none: the planner finds the object by colour, as it did)
and the ortho images with that stamp (``/ortho/rgb``, ``/ortho/height``, ``/ortho/known``, exact). For the
``sim-ortho`` map source the recorded ortho map *is* the source's output, so replay starts at planning.
A map source that records camera frames (``MapFrame.frames``) and has a map replayer of its name in
:mod:`vbm.common.registry` gets its mapping re-run from the recorded frames: the re-made map is compared
with the recorded one (exactly) and planning runs on the re-made map.
A decision matches when the method, the candidate count and every candidate's pose, grid index and score
are equal (exact float equality), and so is the object it was for (when the recording names one). A recorded
planning error (``{"error": code}``: ``no_plan``, ``no_target``, ``unreachable``) matches when the planner
raises the same code with the same message again.
"""

from __future__ import annotations

import copy
import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from vbm.common import registry
from vbm.common.config import Config, ConfigError, validate
from vbm.common.robot_description import RobotDescriptionError, load_description, use_robot
from vbm.common.workspace import Workspace
from vbm.mapping.fine import FineLayer
from vbm.mapping.orthomap import OrthoMap
from vbm.policy.plan import AUTO_BEFORE
from vbm.policy.planner import PlanInputs, PlanningError, Target

MAGIC = b"\x89MCAP0\r\n"


class ReplayError(RuntimeError):
    """The file cannot be replayed at all (missing, not MCAP, nothing readable); the text says why."""


def check_file(path: Path) -> None:
    """``path`` is a regular file that starts with the MCAP magic.

    Raises:
        ReplayError: it does not exist, is a folder or a device, or is not an MCAP file (the text says which).
    """
    if not path.exists():
        raise ReplayError(f"{path}: no such file")
    if path.is_dir():
        raise ReplayError(f"{path} is a folder, not an MCAP recording")
    if not path.is_file():
        raise ReplayError(f"{path} is not an MCAP recording (a device or other special file, not a regular file)")
    try:
        with open(path, "rb") as f:
            head = f.read(len(MAGIC))
    except OSError as exc:
        raise ReplayError(f"{path}: cannot be read ({exc.strerror or exc})") from None
    if head != MAGIC:
        size = path.stat().st_size
        raise ReplayError(f"{path}: not an MCAP file ({size} bytes, no MCAP magic at the start)")


# ----------------------------------------------------------------------------------- reading past damage
# MCAP record opcodes (https://mcap.dev/spec)
_HEADER, _FOOTER, _SCHEMA, _CHANNEL, _MESSAGE, _CHUNK, _MESSAGE_INDEX = 0x01, 0x02, 0x03, 0x04, 0x05, 0x06, 0x07
_ATTACHMENT, _METADATA, _DATA_END = 0x09, 0x0C, 0x0F
# what the data section may hold (the header only at its start; records 0x80.. are private, skipped)
_DATA_RECORDS = (_SCHEMA, _CHANNEL, _MESSAGE, _CHUNK, _MESSAGE_INDEX, _ATTACHMENT, _METADATA, _DATA_END)
_FOOTER_LEN = 1 + 8 + 8 + 8 + 4  # opcode, length, summary start, summary offset start, summary crc
_COMPRESSIONS = ("", "zstd", "lz4")


_STRICT = None  # the strict record reader's class (made on first use: mcap is imported lazily)


class _Damage(Exception):
    """The record at a position cannot be read. ``end``: where it ends, when its own header says so
    consistently (a chunk whose data is corrupt); None: the position is not trustworthy, resynchronise."""

    def __init__(self, why: str, end: int | None = None, chunk: dict | None = None):
        super().__init__(why)
        self.why, self.end, self.chunk = why, end, chunk


@dataclass
class LostPart:
    """A stretch of the file that could not be read (see :class:`McapWalk`)."""

    offset: int  # first byte
    size: int  # bytes
    why: str
    chunks: int | None = None  # chunks in it, where known (None: unknown)
    messages: int | None = None  # messages in it, from the message indexes (None: unknown)
    times: tuple[int, int] | None = None  # log-time range of the messages in it (ns), where known
    chunk_no: int | None = None  # the (first) chunk's number in the file, 1-based, where known
    tear: bool = False  # the stretch is the end of a file that was cut (the writer killed)

    def text(self) -> str:
        what = "the end of the file" if self.tear else "chunk" if self.chunks == 1 else "a damaged part"
        if self.chunk_no is not None and not self.tear:
            what += f" {self.chunk_no}"
        n = "" if self.messages is None else f", {self.messages} message{'' if self.messages == 1 else 's'}"
        c = "" if self.chunks in (None, 1) or self.tear else f", {self.chunks} chunks"
        t = "" if self.times is None else f", log times {self.times[0]}..{self.times[1]} ns"
        return f"{what} at byte {self.offset} ({self.size} bytes{c}{n}{t}) skipped: {self.why}"


class McapWalk:
    """Every readable record of an MCAP file, in file order, reading past damage.

    A chunk whose CRC or decompression fails is lost and reading goes on with the record after it; where a
    record's own header cannot be trusted (a broken length, a cut), reading resumes at the next record the
    file's chunk index names when the summary is intact (its CRC checks), else at the next chunk record
    found by scanning forward (opcode 0x06, a plausible length, a consistent header, data whose
    decompression and CRC check out). What is skipped is in :attr:`lost`, with the number of messages it
    held where the message indexes say so. Channels whose records were lost are taken from the summary
    when there is one; messages on a channel that is known nowhere are counted in :attr:`orphans`.

    ``records()`` yields :class:`mcap.records.Schema`, ``Channel`` (each before its first message),
    ``Message``, ``Metadata`` and ``Attachment``.
    """

    def __init__(self, path: Path | str):
        self.path = Path(path)
        self.size = 0
        self.complete = False  # the file has its footer (and the magic at the end)
        self.data_end = False  # the data section's end record was reached
        self.summary = None  # mcap.summary.Summary, when the summary section is intact
        self.total_messages: int | None = None  # from the summary's statistics
        self.total_chunks: int | None = None
        self.lost: list[LostPart] = []
        self.crc_note: str | None = None  # the data section's CRC does not match (damage outside the chunks)
        self.orphans: dict[int, int] = {}  # channel id -> messages dropped: the channel's definition was lost
        self.chunks_read = 0
        self._starts: set[int] = set()  # chunk offsets from the chunk index

    # -------------------------------------------------------------- the summary (chunk index), if intact
    def _read_summary(self, buf) -> int:
        """Read the footer and summary; returns where the data section ends at the latest."""
        import zlib

        from mcap.reader import _read_summary_from_stream_reader
        from mcap.stream_reader import StreamReader

        size = self.size
        at = size - len(MAGIC) - _FOOTER_LEN
        if at < len(MAGIC) or buf[size - len(MAGIC) :] != MAGIC or buf[at] != _FOOTER:
            return size
        if int.from_bytes(buf[at + 1 : at + 9], "little") != _FOOTER_LEN - 9:
            return size
        start = int.from_bytes(buf[at + 9 : at + 17], "little")
        crc = int.from_bytes(buf[at + 25 : at + 29], "little")
        self.complete = True
        if start == 0 or not len(MAGIC) <= start <= at:
            return at
        if crc and zlib.crc32(buf[start : at + 25]) != crc:
            return at  # a damaged summary is not trusted: read sequentially
        try:
            import io

            s = _read_summary_from_stream_reader(
                StreamReader(io.BytesIO(buf[start:size]), skip_magic=True, record_size_limit=size)
            )
        except Exception:  # noqa: BLE001 - no usable summary: read sequentially
            return at
        if s is not None and all(ci.chunk_start_offset + ci.chunk_length <= start for ci in s.chunk_indexes):
            self.summary = s
            self._starts = {ci.chunk_start_offset for ci in s.chunk_indexes}
            self.total_chunks = len(s.chunk_indexes)
            if s.statistics is not None:
                self.total_messages = s.statistics.message_count
        return start

    # -------------------------------------------------------------- parsing one record
    @staticmethod
    def _stream(data: bytes):
        """A record reader over ``data`` that raises on a short read (the mcap library's returns less)."""
        global _STRICT
        if _STRICT is None:
            from mcap.data_stream import ReadDataStream
            from mcap.exceptions import EndOfFile

            class Strict(ReadDataStream):
                def read(self, length: int) -> bytes:
                    got = super().read(length)
                    if len(got) != length:
                        raise EndOfFile()
                    return got

            _STRICT = Strict
        import io

        return _STRICT(io.BytesIO(data))

    def _chunk(self, buf, pos: int, end: int, strict: bool) -> list:
        """The records of the chunk at ``pos`` (record ends at ``end``). Raises _Damage."""
        import zlib

        body = bytes(buf[pos + 9 : end])
        try:
            s = self._stream(body)
            t0, t1, usize, ucrc = s.read8(), s.read8(), s.read8(), s.read4()
            clen = s.read4()
            comp = s.read(clen).decode() if clen <= 8 else None
            dlen = s.read8() if comp is not None else -1
        except Exception:  # noqa: BLE001
            raise _Damage("the chunk's header is cut or malformed") from None
        if comp not in _COMPRESSIONS or dlen != len(body) - (8 + 8 + 8 + 4 + 4 + clen + 8):
            raise _Damage("the chunk's header is inconsistent")
        head = {"times": (t0, t1) if t0 <= t1 else None}
        data = body[len(body) - dlen :]
        if strict and ucrc == 0:
            raise _Damage("no CRC to check a found chunk against")
        try:
            if comp == "zstd":
                import zstandard

                data = zstandard.ZstdDecompressor().decompress(data, max_output_size=usize)
            elif comp == "lz4":
                import lz4.frame

                data = lz4.frame.decompress(data)
        except Exception as exc:  # noqa: BLE001 - zstd/lz4 errors vary by library
            raise _Damage(f"decompression failed ({exc.__class__.__name__})", end, head) from None
        if len(data) != usize:
            raise _Damage(f"decompressed to {len(data)} bytes, the header says {usize}", end, head)
        if ucrc and zlib.crc32(data) != ucrc:
            raise _Damage("CRC mismatch", end, head)
        try:
            return self._inner(data)
        except Exception as exc:  # noqa: BLE001
            raise _Damage(f"its records are malformed ({exc.__class__.__name__})", end, head) from None

    def _inner(self, data: bytes) -> list:
        from mcap.records import Channel, Message, Schema

        out, pos, n = [], 0, len(data)
        while pos < n:
            if n - pos < 9:
                raise ValueError("cut record")
            op, length = data[pos], int.from_bytes(data[pos + 1 : pos + 9], "little")
            end = pos + 9 + length
            if end > n:
                raise ValueError("record runs past the chunk")
            if op == _SCHEMA:
                out.append(Schema.read(self._stream(data[pos + 9 : end])))
            elif op == _CHANNEL:
                out.append(Channel.read(self._stream(data[pos + 9 : end])))
            elif op == _MESSAGE:
                out.append(Message.read(self._stream(data[pos + 9 : end]), length))
            pos = end
        return out

    def _record(self, buf, pos: int, limit: int) -> tuple[int, int, list]:
        """(opcode, end, records) of the record at ``pos``. Raises _Damage."""
        from mcap.records import Attachment, DataEnd, Metadata

        if limit - pos < 9:
            raise _Damage("the file is cut inside a record's header")
        op, length = buf[pos], int.from_bytes(buf[pos + 1 : pos + 9], "little")
        end = pos + 9 + length
        if pos in self._starts:  # the chunk index says a chunk starts here: read it as one (a flipped opcode)
            op = _CHUNK
        elif op not in _DATA_RECORDS and op < 0x80 and not (op == _HEADER and pos == len(MAGIC)):
            raise _Damage(f"no data-section record starts here (opcode 0x{op:02x})")
        if end > limit:
            raise _Damage(f"a record of {length} bytes runs past the end of the data")
        if op == _CHUNK:
            return op, end, self._chunk(buf, pos, end, strict=False)
        if op == _MESSAGE_INDEX:
            n = int.from_bytes(buf[pos + 11 : pos + 15], "little") if length >= 6 else -1
            if n < 0 or n % 16 or length != 6 + n:
                raise _Damage("a malformed message index record")
            return op, end, []
        if op in (_SCHEMA, _CHANNEL, _MESSAGE, _METADATA, _ATTACHMENT, _DATA_END):
            try:
                if op == _METADATA:
                    return op, end, [Metadata.read(self._stream(bytes(buf[pos + 9 : end])))]
                if op == _ATTACHMENT:
                    return op, end, [Attachment.read(self._stream(bytes(buf[pos + 9 : end])))]
                if op == _DATA_END:
                    return op, end, [DataEnd.read(self._stream(bytes(buf[pos + 9 : end])))]
                return op, end, self._inner(bytes(buf[pos:end]))
            except Exception as exc:  # noqa: BLE001
                raise _Damage(f"a malformed record (opcode 0x{op:02x}, {exc.__class__.__name__})") from None
        return op, end, []  # indexes, statistics, header: not copied

    # -------------------------------------------------------------- resynchronising
    def _next_start(self, buf, pos: int, limit: int) -> int | None:
        """Where reading can resume after ``pos``: the next indexed record (summary), else the next chunk
        found by scanning (its data checked)."""
        if self.summary is not None:
            s = self.summary
            starts = [ci.chunk_start_offset for ci in s.chunk_indexes]
            starts += [m.offset for m in s.metadata_indexes] + [a.offset for a in s.attachment_indexes]
            later = [o for o in starts if pos < o < limit]
            return min(later) if later else None
        at = pos
        while True:
            at = buf.find(bytes([_CHUNK]), at + 1, limit)
            if at < 0:
                return None
            length = int.from_bytes(buf[at + 1 : at + 9], "little")
            if length < 40 or at + 9 + length > limit:
                continue
            clen = int.from_bytes(buf[at + 37 : at + 41], "little")
            if clen > 8 or int.from_bytes(buf[at + 41 + clen : at + 49 + clen], "little") != length - 40 - clen:
                continue
            try:
                self._chunk(buf, at, at + 9 + length, strict=True)
            except _Damage:
                continue
            return at

    def _index_messages(self, buf, pos: int, end: int) -> tuple[int | None, int | None]:
        """(chunks, messages) the chunk index puts in [pos, end), where there is one."""
        if self.summary is None:
            return None, None
        chunks = messages = 0
        for ci in self.summary.chunk_indexes:
            if pos <= ci.chunk_start_offset < end:
                chunks += 1
                for off in ci.message_index_offsets.values():
                    n = self._index_entries(buf, off)
                    if n is None:
                        return chunks, None
                    messages += n
        return chunks, messages

    def _index_entries(self, buf, off: int) -> int | None:
        """Entries of the message index record at ``off`` (None: there is none)."""
        if off + 15 > self.size or buf[off] != _MESSAGE_INDEX:
            return None
        return int.from_bytes(buf[off + 11 : off + 15], "little") // 16

    def _chunk_no(self, pos: int) -> int | None:
        if self.summary is None:
            return None
        starts = sorted(ci.chunk_start_offset for ci in self.summary.chunk_indexes)
        return starts.index(pos) + 1 if pos in starts else None

    # -------------------------------------------------------------- the walk
    def records(self):
        """Yield every readable record (see class doc); :attr:`lost` etc. are final once it is exhausted."""
        import mmap
        import os

        with open(self.path, "rb") as f:
            if os.fstat(f.fileno()).st_size < len(MAGIC):
                return  # nothing to read (an empty mapping is an error)
            buf = mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ)
        with buf:
            self.size = len(buf)
            limit = self._read_summary(buf)
            seen: tuple[set[int], set[int]] = (set(), set())  # schema ids, channel ids already yielded
            pos = len(MAGIC)
            last_lost: LostPart | None = None  # the part just lost: the message indexes after it count for it
            while pos < limit:
                try:
                    op, end, got = self._record(buf, pos, limit)
                except _Damage as d:
                    nxt, last_lost = self._lost_part(buf, pos, limit, d, last_lost)
                    if nxt is None:
                        break
                    pos = nxt
                    continue
                if op == _MESSAGE_INDEX and last_lost is not None and self.summary is None:
                    n = self._index_entries(buf, pos)  # the lost chunk's own index follows it
                    last_lost.messages = (last_lost.messages or 0) + (n or 0)
                elif op != _MESSAGE_INDEX:
                    last_lost = None
                if op == _CHUNK:
                    self.chunks_read += 1
                yield from self._readable(buf, pos, got, seen)
                if op == _DATA_END:
                    break
                pos = end
            yield from self._summary_channels(seen)

    def _lost_part(self, buf, pos: int, limit: int, d, last_lost):
        """Damage at ``pos``: record the lost part (joined to the one just before it) and find where reading goes
        on. Returns (the next record's offset or None: stop, the part just lost)."""
        nxt = d.end if d.end is not None else self._next_start(buf, pos, limit)  # exactly the chunk, or a scan
        stop = limit if nxt is None else nxt
        part = LostPart(pos, stop - pos, d.why, chunk_no=self._chunk_no(pos))
        part.chunks, part.messages = self._index_messages(buf, pos, stop)
        if d.chunk is not None:
            part.chunks = 1
            part.times = d.chunk.get("times")
            if part.chunk_no is None and all(p.chunks is not None for p in self.lost):
                part.chunk_no = self.chunks_read + sum(p.chunks for p in self.lost) + 1
        if nxt is None and not self.complete:
            if buf[pos] in (_MESSAGE_INDEX, _DATA_END):
                return None, last_lost  # cut in an index or the end record: no data lost, the file is only torn
            part.tear = True
            if buf[pos] == _CHUNK and part.chunks is None:
                part.chunks = 1  # the chunk being written when the file was cut
            part.why = f"cut off by the tear ({d.why})"
        if last_lost is not None and last_lost.offset + last_lost.size == pos and not part.tear:
            last_lost.size += part.size  # one stretch of damage, reported once
            last_lost.chunks = _add(last_lost.chunks, part.chunks)
            last_lost.messages = _add(last_lost.messages, part.messages)
        else:
            self.lost.append(part)
            last_lost = part
        return nxt, last_lost

    def _readable(self, buf, pos: int, got, seen: tuple[set[int], set[int]]):
        """Yield the records read at ``pos``: each schema and channel once (one lost with a chunk comes from the
        summary before its first message), a message only on a known channel (else it is counted an orphan)."""
        from mcap.records import Channel, DataEnd, Message, Schema

        schemas, channels = seen
        s = self.summary
        for r in got:
            if isinstance(r, Schema):
                if r.id in schemas:
                    continue
                schemas.add(r.id)
            elif isinstance(r, Channel):
                if r.id in channels:
                    continue
                if r.schema_id and r.schema_id not in schemas and s is not None and r.schema_id in s.schemas:
                    schemas.add(r.schema_id)
                    yield s.schemas[r.schema_id]
                channels.add(r.id)
            elif isinstance(r, Message) and r.channel_id not in channels:
                ch = s.channels.get(r.channel_id) if s is not None else None
                if ch is None:
                    self.orphans[r.channel_id] = self.orphans.get(r.channel_id, 0) + 1
                    continue
                if ch.schema_id and ch.schema_id not in schemas and ch.schema_id in s.schemas:
                    schemas.add(ch.schema_id)
                    yield s.schemas[ch.schema_id]
                channels.add(ch.id)
                yield ch
            elif isinstance(r, DataEnd):
                self.data_end = True
                if r.data_section_crc and _crc32(buf, pos) != r.data_section_crc and not self.lost:
                    self.crc_note = (
                        "the data section's CRC does not match: damage outside the CRC-checked chunks "
                        "(metadata or index records may be wrong)"
                    )
                continue
            yield r

    def _summary_channels(self, seen: tuple[set[int], set[int]]):
        """The channels (and their schemas) of the summary whose records were lost with a chunk."""
        schemas, channels = seen
        s = self.summary
        for ch in s.channels.values() if s is not None else ():
            if ch.id not in channels:
                if ch.schema_id and ch.schema_id not in schemas and ch.schema_id in s.schemas:
                    schemas.add(ch.schema_id)
                    yield s.schemas[ch.schema_id]
                channels.add(ch.id)
                yield ch

    @property
    def messages_lost(self) -> int | None:
        """Messages known to be lost (None: some lost part's count is unknown)."""
        n = sum(self.orphans.values())
        for p in self.lost:
            if p.messages is None:
                return None
            n += p.messages
        return n

    @property
    def damaged(self) -> bool:
        """Something readable in the file was not read (a lost part or orphaned messages)."""
        return bool(self.lost or self.orphans or self.crc_note)

    def notes(self) -> list[str]:
        """One line per lost part (and for orphaned messages, a CRC mismatch)."""
        out = [p.text() for p in self.lost]
        if self.orphans:
            out.append(
                f"{sum(self.orphans.values())} messages on {len(self.orphans)} channels whose definition was lost "
                "skipped (no summary to take it from)"
            )
        if self.crc_note:
            out.append(self.crc_note)
        return out


def _crc32(buf, end: int, step: int = 1 << 24) -> int:
    """CRC-32 of ``buf[:end]``, read in pieces (no copy of a large file)."""
    import zlib

    crc = 0
    for a in range(0, end, step):
        crc = zlib.crc32(buf[a : min(a + step, end)], crc)
    return crc


def _add(a: int | None, b: int | None) -> int | None:
    return None if a is None or b is None else a + b


@dataclass
class Recording:
    """What :func:`read_recording` found."""

    path: Path
    config: dict | None = None
    versions: dict | None = None
    inputs: dict[int, dict] = field(default_factory=dict)  # episode -> plan_inputs JSON
    decisions: dict[int, dict] = field(default_factory=dict)  # episode -> decision JSON
    outcomes: dict[int, dict] = field(default_factory=dict)
    started: set[int] = field(default_factory=set)  # episodes whose start was recorded
    images: dict[tuple[str, int], np.ndarray] = field(default_factory=dict)  # (topic, stamp_ns) -> array
    frames: dict[int, list[dict]] = field(default_factory=dict)  # episode -> camera frames, recorded order
    _open: dict[tuple[int, str], dict] = field(default_factory=dict)  # (episode, camera) -> frame being read
    episode: int | None = None  # the episode being read
    topics: dict[str, int] = field(default_factory=dict)  # message counts
    messages: int = 0
    complete: bool = False  # footer reached
    skipped: list[str] = field(default_factory=list)  # messages (and metadata) that could not be read
    stopped: str | None = None  # why reading stopped early (a torn file)
    lost: list[str] = field(default_factory=list)  # parts of the file skipped (corrupt chunks), one line each
    lost_seen: int = 0
    walk: McapWalk | None = None  # how the file was read (lost parts, totals from the summary)


def _decode_image(data: bytes) -> tuple[np.ndarray, int]:
    from foxglove_schemas_protobuf.RawImage_pb2 import RawImage

    m = RawImage.FromString(data)
    dtype, ch = {"rgb8": ("u1", 3), "mono8": ("u1", 1), "32FC1": ("<f4", 1)}[m.encoding]
    arr = np.frombuffer(m.data, dtype=dtype)
    row = m.step // np.dtype(dtype).itemsize
    arr = arr.reshape(m.height, row)[:, : m.width * ch].reshape(
        (m.height, m.width, ch) if ch > 1 else (m.height, m.width)
    )
    return arr.copy(), m.timestamp.seconds * 1_000_000_000 + m.timestamp.nanos


def _decode_points(data: bytes) -> tuple[np.ndarray, int]:
    """A foxglove.PointCloud of float32 x, y, z (as :meth:`vbm.logs.recorder.McapRecorder.points` writes it) ->
    ((N, 3) float32, its stamp in ns)."""
    from foxglove_schemas_protobuf.PointCloud_pb2 import PointCloud

    m = PointCloud.FromString(data)
    layout = [(f.name, f.offset, f.type) for f in m.fields]
    if m.point_stride != 12 or layout != [("x", 0, 7), ("y", 4, 7), ("z", 8, 7)] or len(m.data) % 12:
        raise ValueError(f"a point cloud of float32 x, y, z was expected, got stride {m.point_stride}, {layout}")
    arr = np.frombuffer(m.data, dtype="<f4").reshape(-1, 3).astype(np.float32)
    return arr, m.timestamp.seconds * 1_000_000_000 + m.timestamp.nanos


IMAGE_TOPICS = (
    *(f"{p}/{n}" for p in ("/ortho", "/ortho/detail") for n in ("rgb", "height", "known")),
    "/ortho/fine/state",
)


def read_recording(path: Path | str) -> Recording:
    """Read a recording in file order, past damage (:class:`McapWalk`); never raises on a torn or corrupt file
    (see :attr:`Recording.stopped`, :attr:`Recording.lost`).

    Raises:
        ReplayError: the file is missing, not a regular file, not an MCAP file, or holds nothing readable.
    """
    from mcap.records import Channel, Message, Metadata

    path = Path(path)
    check_file(path)
    rec = Recording(path)
    channels: dict[int, Channel] = {}
    walk = McapWalk(path)
    for r in walk.records():
        if len(walk.lost) > rec.lost_seen:  # a part was lost just before this record
            rec.lost_seen = len(walk.lost)
            rec.episode = None  # the episode's start may be in the lost part: frames after it are not attributed
            rec._open.clear()
        if isinstance(r, Channel):
            channels[r.id] = r
        elif isinstance(r, Metadata):
            if r.name == "config":
                try:
                    rec.config = json.loads(r.metadata.get("json", "null"))
                except (ValueError, RecursionError) as exc:
                    rec.skipped.append(f"metadata 'config' is not valid JSON ({exc.__class__.__name__}); ignored")
            elif r.name == "versions":
                rec.versions = dict(r.metadata)
        elif isinstance(r, Message):
            ch = channels.get(r.channel_id)
            if ch is None:
                continue
            rec.messages += 1
            rec.topics[ch.topic] = rec.topics.get(ch.topic, 0) + 1
            try:
                _take(rec, ch.topic, r.data)
            except Exception as exc:  # noqa: BLE001 - one bad message is skipped, never ends the read
                rec.skipped.append(
                    f"message on {ch.topic} at log time {r.log_time} ns skipped: "
                    f"{exc.__class__.__name__}: {str(exc).splitlines()[0][:120] if str(exc) else ''}"
                )
    rec.complete = walk.complete
    rec.walk = walk
    rec.lost = walk.notes()
    size = walk.size
    tear = next((p for p in walk.lost if p.tear), None)
    if tear is not None:
        rec.stopped = (
            f"the file ends inside a record (recorder killed, or file cut) at byte {tear.offset} of {size}; "
            f"{rec.messages} messages read before it"
        )
    elif not walk.complete:
        rec.stopped = (
            f"the file ends without a footer (the recorder did not finish, or the file was cut at byte {size})"
        )
    if rec.messages == 0 and (rec.stopped or rec.lost):
        why = rec.stopped or rec.lost[0]
        raise ReplayError(f"{path}: nothing readable ({why})")
    ours = rec.config is not None or any(t.startswith("/vbm/") for t in rec.topics)
    if not ours:
        what = ", ".join(sorted(rec.topics)[:5]) or "no messages"
        raise ReplayError(f"{path}: not a recording of this stack (no vbm config and no /vbm/ topics; has {what})")
    return rec


def _camera(rec: Recording, name: str, new: bool = False) -> dict:
    """The frame of camera ``name`` being read (``new``: a colour image starts the next frame)."""
    ep = -1 if rec.episode is None else rec.episode
    key = (ep, name)
    if new or key not in rec._open:
        rec._open[key] = {"camera": name}
        rec.frames.setdefault(ep, []).append(rec._open[key])
    return rec._open[key]


def _take_camera(rec: Recording, topic: str, data: bytes) -> None:
    """``/cams/<name>/{color,depth,calibration}`` -> the episode's frames (pose: ``/vbm/cams/<name>``)."""
    _, _, name, kind = topic.split("/", 3)
    f = _camera(rec, name, new=kind == "color")
    if kind == "calibration":
        from foxglove_schemas_protobuf.CameraCalibration_pb2 import CameraCalibration

        cal = CameraCalibration.FromString(data)
        f["K"] = np.asarray(cal.K, dtype=np.float64).reshape(3, 3)
        D = np.asarray(cal.D, dtype=np.float64)
        if D.any():  # the lens distortion of the recorded images (an undistorted camera's frame has no "D")
            f["distortion_model"], f["D"] = cal.distortion_model, D
    elif kind in ("color", "depth"):
        arr, stamp = _decode_image(data)
        f["rgb" if kind == "color" else "depth"] = arr
        f["stamp_ns"] = stamp


def _take(rec: Recording, topic: str, data: bytes) -> None:
    if topic.startswith("/cams/"):
        _take_camera(rec, topic, data)
    elif topic.startswith("/vbm/cams/"):
        d = json.loads(data)
        f = _camera(rec, topic.split("/")[3])
        if "T_world_camera" in d:
            T = np.asarray(d["T_world_camera"], dtype=np.float64)
            if T.shape != (4, 4):
                raise ValueError(f"T_world_camera must be 4 x 4, got shape {T.shape}")
            f["T_world_camera"] = T
        if "sigma_m" in d:
            s = d["sigma_m"]
            if not isinstance(s, (int, float)) or not 0.0 <= s < 1.0:
                raise ValueError(f"sigma_m must be a 1-sigma in [0, 1) m, got {s!r}")
            f["sigma_m"] = float(s)
        if "n_frames" in d:
            if not isinstance(d["n_frames"], int) or d["n_frames"] < 1:
                raise ValueError(f"n_frames must be a positive integer, got {d['n_frames']!r}")
            f["n_frames"] = d["n_frames"]
    elif topic == "/vbm/episode":
        rec.episode = int(json.loads(data)["episode"])
        rec.started.add(rec.episode)
    elif topic in IMAGE_TOPICS:
        arr, stamp = _decode_image(data)
        rec.images[(topic, stamp)] = arr
    elif topic == "/ortho/edge_points":
        arr, stamp = _decode_points(data)
        rec.images[(topic, stamp)] = arr
    elif topic == "/vbm/plan_inputs":
        d = json.loads(data)
        rec.inputs[int(d["episode"])] = d
    elif topic == "/vbm/decision":
        d = json.loads(data)
        rec.decisions[int(d["episode"])] = d
    elif topic == "/vbm/outcome":
        d = json.loads(data)
        rec.outcomes[int(d["episode"])] = d


def plan_inputs(rec: Recording, episode: int):
    """Rebuild the :class:`vbm.policy.planner.PlanInputs` of one recorded decision (exact)."""

    d = rec.inputs[episode]
    stamp = int(d["ortho_stamp_ns"])

    def layers(prefix: str) -> dict:
        try:
            return {
                "rgb": rec.images[(f"{prefix}/rgb", stamp)],
                "height": rec.images[(f"{prefix}/height", stamp)],
                "known": rec.images[(f"{prefix}/known", stamp)] > 0,
            }
        except KeyError as exc:
            raise ReplayError(f"episode {episode}: ortho image {exc.args[0][0]} at stamp {stamp} is missing") from None

    detail = None
    if d.get("detail_workspace"):
        detail = OrthoMap(**layers("/ortho/detail"), workspace=Workspace(**d["detail_workspace"]))
    try:
        fine = _fine_layer(rec, d, stamp, episode)
        om = OrthoMap(
            **layers("/ortho"),
            workspace=Workspace(**d["workspace"]),
            detail=detail,
            sigma_m=d.get("sigma_m"),
            fine=fine,
            edge_points=_edge_points(rec, d, stamp, episode),
        )
    except ValueError as exc:  # OrthoMapError: a recorded sigma_m out of range, a fine layer off its grid
        raise ReplayError(f"episode {episode}: recorded ortho map: {str(exc).splitlines()[0]}") from None
    target = d.get("target")
    if target is not None:
        try:
            target = Target.from_dict(target)
        except ValueError as exc:
            raise ReplayError(f"episode {episode}: recorded {str(exc).splitlines()[0]}") from None
    return PlanInputs(om, tuple(float(v) for v in d["robot_pose"]), d.get("scene") or None, target)


def _fine_layer(rec: Recording, d: dict, stamp: int, episode: int):
    """The recorded map's fine layer (:mod:`vbm.mapping.fine`), or None where it had none."""
    if not d.get("fine_workspace"):
        return None
    state = _recorded(rec, "/ortho/fine/state", stamp, episode)
    return FineLayer(state, Workspace(**d["fine_workspace"])).with_tables()


def _edge_points(rec: Recording, d: dict, stamp: int, episode: int):
    """The recorded map's edge points (:mod:`vbm.mapping.edges`), or None where it had none."""
    if not d.get("edge_points"):
        return None
    return _recorded(rec, "/ortho/edge_points", stamp, episode, "the map's")


def _recorded(rec: Recording, topic: str, stamp: int, episode: int, what: str = "ortho image") -> np.ndarray:
    """The array recorded on ``topic`` at ``stamp``; :class:`ReplayError` naming it (``what topic``) where it is
    missing."""
    arr = rec.images.get((topic, stamp))
    if arr is None:
        raise ReplayError(f"episode {episode}: {what} {topic} at stamp {stamp} is missing")
    return arr


MAP_LAYERS = ("rgb", "height", "known")


def same_map(a: OrthoMap, b: OrthoMap) -> bool:
    """Two ortho maps are identical, their detail crops, fine layers and edge points included (layers bit for bit,
    same workspaces)."""
    if a.workspace != b.workspace or not all(np.array_equal(getattr(a, n), getattr(b, n)) for n in MAP_LAYERS):
        return False
    if (a.fine is None) != (b.fine is None) or (a.edge_points is None) != (b.edge_points is None):
        return False
    if a.edge_points is not None and not np.array_equal(a.edge_points, b.edge_points):
        return False
    if a.fine is not None and (a.fine.workspace != b.fine.workspace or not np.array_equal(a.fine.state, b.fine.state)):
        return False
    if (a.detail is None) != (b.detail is None):
        return False
    return a.detail is None or same_map(a.detail, b.detail)


def recorded_tree(rec: Recording) -> Config:
    """The config tree the recording was made with (its ``tree``; a recording from before the tree was stored
    ran on the defaults of every section it does not name, as they were then: the keys added since are set to
    what ran before them; an unreadable config: the defaults of today)."""
    if rec.config is None:
        return validate(Config, {}, "the defaults")
    meta = rec.config
    tree = copy.deepcopy(meta.get("tree") or {"workspace": meta.get("workspace") or {}})
    policy = tree.setdefault("policy", {})
    if isinstance(policy, dict):
        policy.setdefault("runtime", "torch")  # recorded before ONNX Runtime ran the networks: torch did
        policy.setdefault("ragged_edges", False)  # recorded before a camera map's ragged boxes were rectangles
        policy.setdefault("ragged_bleed", 0.0)  # ... and before they were taken smaller by the map's bleed
        policy.setdefault("fine_veto", False)  # recorded before the fine layer turned down the poses it kept
        policy.setdefault("stage1_model", None)  # recorded before stage1_families was the default
        policy.setdefault("shadow_cells", 0)  # recorded before the floor beside the robot's box was its shadow
        policy.setdefault("ragged_clearance_sigmas", None)  # ... and before ragged maps had their own clearance
        policy.setdefault("map_fallback", False)  # ... and before an empty region fell back on the map's checks
        policy.setdefault("costmap_fine", False)  # ... and before the costmap took the fine layer's cells
        policy.setdefault("check_cheaper", False)  # ... and before the cheaper poses stage 1 left out were checked
        policy.setdefault("ragged_corners", False)  # ... and before a ragged box's corner stopped pulling its edge in
        policy.setdefault("clearance_floor", 0.0)  # ... and before the clearance had a floor on every sensor map
        policy.setdefault("edge_refine", False)  # ... and before a ragged box's sides went where the points end
        policy.setdefault("edge_yaw_faces", False)  # ... and before the points turned a ragged box too
        policy.setdefault("object_top_sigmas", 0.0)  # ... and before the object's top followed its heights' spread
        policy.setdefault("costmap_boxes", False)  # ... and before the costmap blocked the cells fitted boxes reach
    auto = isinstance(policy, dict) and policy.get("stage1_model") == "auto"  # recorded as auto (not the default)
    mapping = tree.setdefault("mapping", {})
    if isinstance(mapping, dict):
        mapping.setdefault("fine_pixel", None)  # recorded before camera maps had a fine layer
        mapping.setdefault("outlier_sigma_ratio", None)  # ... and before a camera stating an outlying error left them
        mapping.setdefault("edge_points", False)  # ... and before maps kept the points by their boxes' edges
    try:
        cfg = validate(Config, tree, "the recording's tree")
    except ConfigError as exc:
        raise ReplayError(str(exc)) from None
    return _auto_as_recorded(cfg) if auto else cfg


def _auto_as_recorded(cfg: Config) -> Config:
    """A tree that recorded ``policy.stage1_model: auto`` for a robot without a model of its own was recorded
    before recordings named the model auto ran, when auto fell back to ``AUTO_BEFORE`` (stage1_families): it
    replays with that one, not with today's default."""
    try:
        own = load_description(cfg.robot.description).model_file("stage1")
    except RobotDescriptionError:
        return cfg  # the robot's own check names the problem where the replay loads it
    if own is not None:
        return cfg
    return cfg.model_copy(update={"policy": cfg.policy.model_copy(update={"stage1_model": AUTO_BEFORE})})


def _remake_map(rec: Recording, episode: int, d: dict):
    """The ortho map re-made from the episode's recorded camera frames, if its map source can (else None)."""

    name = d.get("map_source_name") or ""
    frames = rec.frames.get(episode, [])
    if not frames or not registry.has("map_replayer", name):
        return None
    ws = Workspace(**d["workspace"])
    fn = registry.factory("map_replayer", name)
    missing = [f["camera"] for f in frames if not {"rgb", "depth", "K"} <= set(f)]
    if missing:
        raise ReplayError(f"episode {episode}: camera frames of {missing} are incomplete in the recording")
    return fn(frames, ws, recorded_tree(rec))


def compare(recorded: dict, replayed: dict) -> list[str]:
    """Differences between two decisions (empty: identical). A decision may be a planning error
    (``{"error": code, "reason": text}``); the target is compared when the recorded decision has one."""
    if "error" in recorded or "error" in replayed:
        a, b = (f"{d['error']} ({d.get('reason')})" if "error" in d else "a plan" for d in (recorded, replayed))
        return [] if a == b else [f"recorded {a}, replayed {b}"]
    diffs = []
    if "target" in recorded and recorded["target"] != replayed.get("target"):
        diffs.append(f"target: recorded {recorded['target']}, replayed {replayed.get('target')}")
    for key in ("method", "n_valid"):
        if recorded.get(key) != replayed.get(key):
            diffs.append(f"{key}: recorded {recorded.get(key)!r}, replayed {replayed.get(key)!r}")
    for key in ("poses", "kvu", "scores"):
        a, b = recorded.get(key, []), replayed.get(key, [])
        if len(a) != len(b):
            diffs.append(f"{key}: recorded {len(a)} entries, replayed {len(b)}")
            continue
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            if x != y:
                diffs.append(f"{key}[{i}]: recorded {x}, replayed {y}")
                break
    return diffs


def replay(path: Path | str, planners: dict | None = None) -> dict:
    """Re-plan every recorded decision and compare (see module doc). Returns the report dict.

    Args:
        planners: name -> planner instance to use (default: the registered planner of the recorded name,
            :mod:`vbm.common.registry`).
    """

    rec = read_recording(path)
    planners = dict(planners or {})
    use_robot(recorded_tree(rec).robot.description)  # plan for the recorded robot (the preset before it was stored)
    results = [_replay_one(rec, ep, planners) for ep in sorted(rec.decisions)]
    n = len(results)
    matched = sum(r["match"] for r in results)
    remapped = [r for r in results if "map_match" in r]
    # an episode that started (or has inputs) but has no decision is missing one, unless the loop recorded
    # that there was nothing to decide on (no map, or no plan possible on it)
    nothing = ("no_map", "no_plan", "no_target", "unreachable")
    undecidable = {ep for ep, o in rec.outcomes.items() if o.get("outcome") in nothing}
    incomplete = sorted((set(rec.inputs) | rec.started) - set(rec.decisions) - undecidable)
    return {
        "file": str(rec.path),
        "complete": rec.complete,
        "stopped": rec.stopped,
        "skipped": rec.skipped,
        "lost": rec.lost,  # parts of the file skipped (corrupt chunks), one line each
        "chunks_lost": sum(p.chunks or 0 for p in rec.walk.lost) if rec.walk else 0,
        "messages_lost": rec.walk.messages_lost if rec.walk else 0,  # None: unknown (no index for a lost part)
        "messages": rec.messages,
        "topics": rec.topics,
        "decisions": n,
        "matched": matched,
        "reproduction_rate": matched / n if n else None,
        "episodes_without_decision": incomplete,
        "outcomes": {str(k): v.get("outcome") for k, v in sorted(rec.outcomes.items())},
        "map_source": (rec.config or {}).get("map_source"),
        "maps_remade": len(remapped),
        "maps_matched": sum(r["map_match"] for r in remapped),
        "map_replay": (
            f"re-made from the recorded camera frames ({sum(r['map_match'] for r in remapped)}/{len(remapped)} "
            "identical to the recorded maps)"
            if remapped
            else "recorded ortho map (the map source records no frames to re-run mapping from)"
        ),
        "results": results,
    }


def _replay_one(rec, ep: int, planners: dict) -> dict:
    """Re-map (where frames were recorded) and re-plan decision ``ep``; -> its result item (``match``,
    ``diffs``, ``chosen``, ``planner``, ``map_match``, ``error`` / ``error_code``). ``planners`` caches one
    planner per recorded name."""
    recorded = rec.decisions[ep]
    item = {"episode": ep, "match": False}
    if ep not in rec.inputs:
        item["error"] = "the decision's inputs are missing"
        return item
    d = rec.inputs[ep]
    try:
        inputs = plan_inputs(rec, ep)
        remade = _remake_map(rec, ep, d)
        if remade is not None:
            item["map_match"] = same_map(remade, inputs.ortho)
            inputs.ortho = remade  # plan from the re-made map: the whole pipeline is replayed
        name = d["planner"]
        if name not in planners:
            planners[name] = registry.make("planner", name, Workspace(**d["workspace"]), recorded_tree(rec))
        try:
            plan = planners[name].plan(inputs, int(d["n_candidates"]))
            replayed = plan.decision()
        except PlanningError as exc:  # a recorded error is a decision too; else a difference
            plan, replayed = None, {"error": exc.code, "reason": str(exc).splitlines()[0]}
    except (ReplayError, ValueError, KeyError, TypeError, AttributeError, IndexError) as exc:
        item["error"] = f"{exc.__class__.__name__}: {str(exc)[:200]}" if not isinstance(exc, ReplayError) else str(exc)
        return item
    diffs = compare(recorded, replayed)
    if item.get("map_match") is False:
        diffs.insert(0, "ortho map: the map re-made from the recorded camera frames differs from the recorded one")
    chosen = None if plan is None else plan.chosen
    item.update(match=not diffs, diffs=diffs[:5], chosen=chosen, planner=d.get("planner_label", name))
    if "error" in replayed:
        item["error_code"] = replayed["error"]
    return item
