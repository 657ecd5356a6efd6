"""Reading an MCAP file that may be damaged, the way ``mcap recover`` does: skip, count, resynchronise.

:class:`RecoveringReader` walks the data section record by record.  A record that does not frame
(unknown opcode, a length running past the data) or does not parse (a chunk whose CRC or compression
fails, a field that overruns its record) is recorded as a :class:`Damage` and skipped.  Reading
resumes at the next intact record: from the summary's chunk and metadata indexes when the file
still has a valid summary, else by scanning forward for a record that frames and parses (a chunk
must also pass its CRC).  Two paths reach every chunk, and each covers for the other: the summary's
chunk index (CRC-checked) when the framing is broken, and a scan for chunks that parse and pass their
CRC when the summary is damaged or missing.  The walk never steps over a chunk that one of them
vouches for, so a damaged or forged record length cannot hide an intact chunk; chunks the walk did
not reach are read at the end.  Messages lost in a damaged chunk are counted from the message-index
records that follow it, or from the summary's statistics.  Whatever the file lacks or fails is said:
a cut anywhere (inside a chunk, the summary, the footer, or after the magic), a summary that does not
verify, and a data section whose CRC does not match.  The parse uses the ``mcap`` library's record
classes; only the walking and resynchronising is here.
"""

from __future__ import annotations

import bisect
import struct
import zlib
from collections.abc import Iterator
from dataclasses import dataclass, field
from io import BytesIO

from mcap.data_stream import ReadDataStream
from mcap.opcode import Opcode
from mcap.records import (
    Attachment,
    AttachmentIndex,
    Channel,
    Chunk,
    ChunkIndex,
    DataEnd,
    Footer,
    Header,
    McapRecord,
    Message,
    MessageIndex,
    Metadata,
    MetadataIndex,
    Schema,
    Statistics,
    SummaryOffset,
)
from mcap.stream_reader import breakup_chunk

MAGIC = b"\x89MCAP0\r\n"
_FRAME = 9  # opcode (1) + length (8)
_FOOTER_BODY = 20  # summary_start (8) + summary_offset_start (8) + summary_crc (4)
_READERS = {
    Opcode.ATTACHMENT: Attachment.read, Opcode.ATTACHMENT_INDEX: AttachmentIndex.read,
    Opcode.CHANNEL: Channel.read, Opcode.CHUNK: Chunk.read, Opcode.CHUNK_INDEX: ChunkIndex.read,
    Opcode.DATA_END: DataEnd.read, Opcode.FOOTER: Footer.read, Opcode.HEADER: Header.read,
    Opcode.MESSAGE_INDEX: MessageIndex.read, Opcode.METADATA: Metadata.read,
    Opcode.METADATA_INDEX: MetadataIndex.read, Opcode.SCHEMA: Schema.read, Opcode.STATISTICS: Statistics.read,
    Opcode.SUMMARY_OFFSET: SummaryOffset.read,
}
_KNOWN = frozenset(int(op) for op in Opcode)


class RecordError(ValueError):
    """One record of an MCAP file does not frame or parse."""


@dataclass
class Damage:
    """A damaged stretch of an MCAP file: where, how long, what and how many messages went with it."""

    offset: int  # byte offset of the first damaged byte (the record's opcode)
    skipped: int  # bytes skipped until reading resumed
    record: str  # "chunk", "metadata", ... or "record" when the opcode itself is damaged
    reason: str
    lost_messages: int | None = None  # None: not known (no message index for it survived)

    def describe(self) -> str:
        """Return one line: which record at which byte, why, and the messages lost."""
        lost = "an unknown number of" if self.lost_messages is None else str(self.lost_messages)
        return (f"damaged {self.record} at byte {self.offset} ({self.skipped} bytes skipped: {self.reason}); "
                f"{lost} messages lost")


@dataclass
class Summary:
    """What a valid summary section says about the file."""

    start: int
    schemas: list[Schema] = field(default_factory=list)
    channels: list[Channel] = field(default_factory=list)
    statistics: Statistics | None = None
    resume_offsets: list[int] = field(default_factory=list)  # chunk and metadata starts, sorted
    metadata_names: list[str] = field(default_factory=list)
    chunk_offsets: list[int] = field(default_factory=list)  # the chunk index's starts, sorted


def _parse(op: int, body: bytes | memoryview) -> McapRecord:
    """Return the record of opcode op parsed from its body (RecordError if it overruns or fails)."""
    stream = ReadDataStream(BytesIO(body))
    try:
        rec = Message.read(stream, len(body)) if op == Opcode.MESSAGE else _READERS[op](stream)
    except Exception as e:  # noqa: BLE001 - any failure to parse is damage
        raise RecordError(f"{Opcode(op).name.lower()} does not parse ({type(e).__name__})") from None
    if stream.count > len(body):
        raise RecordError(f"{Opcode(op).name.lower()} overruns its length")
    return rec


def _chunk_records(chunk: Chunk) -> list[McapRecord]:
    """Return the records inside a chunk, its CRC checked (RecordError if damaged)."""
    try:
        return breakup_chunk(chunk, validate_crc=True)
    except Exception as e:  # noqa: BLE001 - a CRC, decompression or framing failure inside the chunk
        raise RecordError(f"chunk contents damaged ({type(e).__name__}: {e})") from None


class RecoveringReader:
    """Yield the intact records of an MCAP file in file order, recording every damaged stretch."""

    def __init__(self, data: bytes) -> None:
        if data[:8] != MAGIC:
            raise RecordError(f"not an MCAP file (starts with {bytes(data[:8])!r})")
        self.data = data
        self.damage: list[Damage] = []
        self.truncated_at: int | None = None  # byte where the file ends early (inside a record, before the footer)
        self.problems: list[str] = []
        self.summary = self._read_summary()
        self._good: list[int] | None = None  # offsets of the chunks an intact path vouches for (lazy)
        self._visited: set[int] = set()  # chunk offsets the walk has read
        self.data_end: int | None = None  # offset of the DataEnd record, where the walk found one

    # -------------------------------------------------------------- summary
    def _read_summary(self) -> Summary | None:
        """Return the summary when the file ends in a footer whose CRC verifies it, else None (and say why)."""
        d, n = self.data, len(self.data)
        foot = n - len(MAGIC) - _FRAME - _FOOTER_BODY
        self.footer_at = foot if foot >= len(MAGIC) and d[foot] == Opcode.FOOTER else None
        if self.footer_at is None:
            return None  # no footer where one belongs: cut short, or a recorder killed before closing (the walk says)
        if d[n - 8:] != MAGIC:
            self.problems.append(f"damaged: the closing magic (bytes {n - 8}-{n - 1}) is overwritten")
        try:
            footer = _parse(Opcode.FOOTER, d[foot + _FRAME:foot + _FRAME + _FOOTER_BODY])
            if footer.summary_start == 0:
                return None  # a file written without a summary
            if not (len(MAGIC) < footer.summary_start <= foot):
                self.problems.append(f"damaged: the footer at byte {foot} points outside the file; "
                                     "read by record framing and a scan for intact chunks")
                return None
            # the footer's CRC covers the summary section and the footer up to its CRC field
            if footer.summary_crc and zlib.crc32(d[footer.summary_start:foot + _FRAME + 16]) != footer.summary_crc:
                self.problems.append(f"damaged: the summary section (bytes {footer.summary_start}-{foot - 1}) fails "
                                     "its CRC; read by record framing and a scan for intact chunks")
                return None
            s = Summary(start=footer.summary_start)
            pos = footer.summary_start
            while pos < foot:
                op, length = d[pos], struct.unpack_from("<Q", d, pos + 1)[0]
                if op not in _KNOWN or pos + _FRAME + length > foot:
                    return None
                rec = _parse(op, d[pos + _FRAME:pos + _FRAME + length])
                if isinstance(rec, Schema):
                    s.schemas.append(rec)
                elif isinstance(rec, Channel):
                    s.channels.append(rec)
                elif isinstance(rec, Statistics):
                    s.statistics = rec
                elif isinstance(rec, ChunkIndex):
                    s.resume_offsets.append(rec.chunk_start_offset)
                elif isinstance(rec, MetadataIndex):
                    s.resume_offsets.append(rec.offset)
                    s.metadata_names.append(rec.name)
                pos += _FRAME + length
        except (RecordError, struct.error):
            self.problems.append(f"damaged: the summary section at byte {footer.summary_start} does not parse; "
                                 "read by record framing and a scan for intact chunks")
            return None
        s.resume_offsets.sort()
        s.chunk_offsets = sorted(o for o in s.resume_offsets if o < s.start and d[o] == Opcode.CHUNK)
        return s

    # -------------------------------------------------------------- walking
    def _end(self) -> int:
        return self.summary.start if self.summary else len(self.data)

    def _frame(self, pos: int) -> tuple[int, int] | None:
        """Return (opcode, end) of a record framed at pos inside the data section, None if it cannot be."""
        end = self._end()
        if pos + _FRAME > end:
            return None
        op = self.data[pos]
        length = struct.unpack_from("<Q", self.data, pos + 1)[0]
        if op not in _KNOWN or pos + _FRAME + length > end:
            return None
        return op, pos + _FRAME + length

    def _read_at(self, pos: int) -> tuple[McapRecord, list[McapRecord], int]:
        """Return (record, records inside it, end) of the record at pos (RecordError if damaged)."""
        framed = self._frame(pos)
        if framed is None:
            raise RecordError("record does not frame")
        op, end = framed
        rec = _parse(op, self.data[pos + _FRAME:end])
        inner = _chunk_records(rec) if isinstance(rec, Chunk) else []
        return rec, inner, end

    def good_chunks(self) -> list[int]:
        """Return the sorted offsets of the chunks an intact path vouches for.

        With a verified summary, its chunk index; without one, every offset where a chunk frames, parses
        and passes its CRC (a scan of the data section: a forged chunk would need a matching CRC).
        """
        if self._good is None:
            if self.summary is not None:
                self._good = list(self.summary.chunk_offsets)
            else:
                d, end, found = self.data, self._end(), []
                q = d.find(bytes([Opcode.CHUNK]), len(MAGIC), end)
                while q != -1:
                    try:
                        rec, _, rec_end = self._read_at(q)
                        if isinstance(rec, Chunk) and rec.uncompressed_crc:
                            found.append(q)
                    except (RecordError, struct.error):
                        pass
                    q = d.find(bytes([Opcode.CHUNK]), q + 1, end)
                self._good = found
        return self._good

    def _next_good(self, start: int) -> int | None:
        """Return the first vouched-for chunk at or after start that the walk has not read, None if none."""
        good = self.good_chunks()
        i = bisect.bisect_left(good, start)
        while i < len(good) and good[i] in self._visited:
            i += 1
        return good[i] if i < len(good) else None

    def _resume(self, start: int) -> int | None:
        """Return the offset of the next intact record at or after start, None if there is none."""
        if self.summary is None:
            good = self._next_good(start)
            other = self._scan(start, good if good is not None else self._end())
            return other if other is not None else good
        for off in self.summary.resume_offsets:
            if off >= start:
                try:
                    self._read_at(off)
                    return off
                except RecordError:
                    continue
        return self.summary.start if start <= self.summary.start else None

    def _scan(self, start: int, limit: int) -> int | None:
        """Return the first offset in [start, limit) where a record frames and parses, ends by limit, and is
        followed by a record that frames (a chunk must pass its CRC); None if there is none."""
        d, end = self.data, self._end()
        for q in range(start, min(limit, end - _FRAME + 1)):
            if d[q] not in _KNOWN or d[q] in (Opcode.HEADER, Opcode.FOOTER):
                continue
            try:
                _, _, rec_end = self._read_at(q)
            except RecordError:
                continue
            if rec_end > limit:
                continue  # it would step over a chunk an intact path vouches for
            # a chunk's CRC vouches for it; any other record must be followed by one that frames
            if d[q] == Opcode.CHUNK or rec_end == end or self._frame(rec_end) is not None:
                return q
        return None

    def records(self) -> Iterator[McapRecord]:
        """Yield schemas, channels, messages and metadata that survive, the summary's definitions first."""
        if self.summary is not None:
            yield from self.summary.schemas
            yield from self.summary.channels
        pos, end = len(MAGIC), self._end()
        seen_metadata: set[str] = set()
        try:
            yield from self._walk(pos, end, seen_metadata)
        finally:
            lost = [n for n in (self.summary.metadata_names if self.summary else []) if n not in seen_metadata]
            if lost and self.damage:
                self.problems.append(f"damaged: metadata records lost: {', '.join(lost)}")

    def _walk(self, pos: int, end: int, seen_metadata: set[str]) -> Iterator[McapRecord]:
        yield from self._walk_framing(pos, end, seen_metadata)
        # chunks an intact path vouches for that the walk did not reach (it stopped, or resumed past them)
        for off in self.good_chunks():
            if off in self._visited:
                continue
            self._visited.add(off)
            try:
                _, inner, _ = self._read_at(off)
            except RecordError:
                continue  # in the summary's index but damaged itself: the walk has said so
            yield from inner
        if self.footer_at is None and self.truncated_at is None:
            self.truncated_at = len(self.data)  # no footer: cut short (or a recorder killed before it closed)
        self._check_data_crc()

    def _check_data_crc(self) -> None:
        """Say so when the data section's CRC (DataEnd) does not match: a record without a CRC of its own changed."""
        if self.data_end is None or self.damage:
            return
        try:
            crc = _parse(Opcode.DATA_END, self.data[self.data_end + _FRAME:self.data_end + _FRAME + 4]).data_section_crc
        except RecordError:
            return
        if crc and zlib.crc32(self.data[:self.data_end]) != crc:
            self.problems.append("damaged: the data section's CRC does not match: a record without a CRC of its "
                                 "own (the header, a metadata record or a message index) was overwritten; every "
                                 "chunk passed its CRC")

    def _walk_framing(self, pos: int, end: int, seen_metadata: set[str]) -> Iterator[McapRecord]:
        open_damage: Damage | None = None  # a damaged chunk whose message indexes may follow
        while pos < end:
            try:
                rec, inner, rec_end = self._read_at(pos)
                guard = self._next_good(pos + 1)  # no record may run over an intact chunk
                if guard is not None and rec_end > guard:
                    raise RecordError(f"record runs over the intact chunk at byte {guard}")
            except RecordError as e:
                op = self.data[pos]
                framed = self._frame(pos)
                kind = Opcode(op).name.lower() if op in _KNOWN else "record"
                # a damaged chunk whose length still frames: skip exactly it, so its message indexes count the loss
                if framed is not None and op == Opcode.CHUNK and (framed[1] == end
                                                                  or self._frame(framed[1]) is not None):
                    nxt = framed[1]
                else:
                    nxt = self._resume(pos + 1)
                if nxt is None:
                    if framed is None and self.summary is None:
                        self.truncated_at = pos
                    else:
                        self.damage.append(Damage(pos, end - pos, kind, str(e)))
                    return
                open_damage = Damage(pos, nxt - pos, kind, str(e), 0 if op == Opcode.CHUNK else None)
                self.damage.append(open_damage)
                pos = nxt
                continue
            if isinstance(rec, MessageIndex):
                if open_damage is not None and open_damage.lost_messages is not None:
                    open_damage.lost_messages += len(rec.records)
            else:
                if open_damage is not None and open_damage.record == "chunk" and open_damage.lost_messages == 0:
                    open_damage.lost_messages = None  # no index followed it: the loss is not known
                open_damage = None
            if isinstance(rec, Chunk):
                self._visited.add(pos)
                yield from inner
            elif isinstance(rec, (Schema, Channel, Message, Metadata)):
                if isinstance(rec, Metadata):
                    seen_metadata.add(rec.name)
                yield rec
            elif isinstance(rec, (DataEnd, Footer)):
                if isinstance(rec, DataEnd):
                    self.data_end = pos
                return
            pos = rec_end

    def expected_messages(self) -> int | None:
        """Return the message count the summary's statistics give, None without a summary."""
        st = self.summary.statistics if self.summary else None
        return st.message_count if st else None
