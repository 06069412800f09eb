"""``vbm-replay FILE --repair OUT``: a torn or damaged recording rewritten as a valid MCAP file.

A recording whose writer died has no summary and no footer, so ``mcap.reader.make_reader`` (and Foxglove)
cannot open it, although every finished chunk in it is intact; a recording with a corrupt chunk (a flipped
bit on a disk or in a copy) fails that chunk's CRC. This reads the file in file order past any damage
(:class:`vbm.logs.replay.McapWalk`: a corrupt chunk is skipped and reading resumes at the next chunk, found
from the chunk index when the summary is intact, else by scanning forward) and writes every schema, channel,
metadata record, attachment and message it could read into a new file with the mcap library's own writer
(chunked, indexed, with a footer). The report says what was kept and what was lost.
"""

from __future__ import annotations

from pathlib import Path

from vbm.logs.replay import McapWalk, ReplayError, check_file


def repair_recording(src: Path | str, dst: Path | str) -> dict:
    """Copy every readable record of ``src`` into a valid MCAP file ``dst``.

    Returns:
        ``{"messages": kept, "channels": n, "metadata": n, "attachments": n, "complete": bool,
        "stopped": str | None, "lost": [line, ...], "chunks_lost": n, "bytes_lost": n,
        "messages_lost": n | None, "messages_total": n | None, "damaged": bool}``.
        ``complete``: ``src`` had its footer; ``stopped``: where a torn ``src`` ends; ``lost``: one line
        per skipped part of ``src``; ``messages_lost``: the messages those parts held, by the message
        indexes (None: unknown for some part, e.g. a torn file's cut-off last chunk); ``messages_total``: by
        the summary's statistics (None: no intact summary); ``damaged``: some record of ``src`` was not
        copied (a lost part, or messages whose channel definition was lost).
    Raises:
        ValueError: ``src`` is missing, not a regular file or not an MCAP file, or ``dst`` is ``src``.
    """
    from mcap.records import Attachment, Channel, Message, Metadata, Schema
    from mcap.writer import CompressionType, Writer

    src, dst = Path(src), Path(dst)
    try:
        check_file(src)
    except ReplayError as exc:
        raise ValueError(str(exc)) from None
    if dst.resolve() == src.resolve():
        raise ValueError("--repair needs another output file than the recording itself")
    out = {"messages": 0, "channels": 0, "metadata": 0, "attachments": 0}
    schema_ids: dict[int, int] = {}
    channel_ids: dict[int, int] = {}
    walk = McapWalk(src)
    dst.parent.mkdir(parents=True, exist_ok=True)
    with open(dst, "wb") as g:
        w = Writer(g, compression=CompressionType.ZSTD, enable_data_crcs=True)  # damage outside chunks shows too
        w.start(profile="", library="vbm-replay --repair")
        for r in walk.records():
            if isinstance(r, Schema):
                schema_ids[r.id] = w.register_schema(r.name, r.encoding, r.data)
            elif isinstance(r, Channel):
                if r.id not in channel_ids:
                    sid = schema_ids.get(r.schema_id, 0)
                    channel_ids[r.id] = w.register_channel(r.topic, r.message_encoding, sid, dict(r.metadata))
                    out["channels"] += 1
            elif isinstance(r, Metadata):
                w.add_metadata(r.name, dict(r.metadata))
                out["metadata"] += 1
            elif isinstance(r, Attachment):
                w.add_attachment(r.create_time, r.log_time, r.name, r.media_type, r.data)
                out["attachments"] += 1
            elif isinstance(r, Message) and r.channel_id in channel_ids:
                w.add_message(channel_ids[r.channel_id], r.log_time, r.data, r.publish_time, r.sequence)
                out["messages"] += 1
        w.finish()
    tear = next((p for p in walk.lost if p.tear), None)
    if tear is not None:
        stopped = f"cut inside a record at byte {tear.offset} of {walk.size}"
    elif not walk.complete:
        stopped = "no footer" + (" (the data section is whole; only the summary is missing)" if walk.data_end else "")
    else:
        stopped = None
    out.update(
        complete=walk.complete,
        stopped=stopped,
        lost=walk.notes(),
        chunks_lost=sum(p.chunks or 0 for p in walk.lost),
        chunks_lost_unknown=any(p.chunks is None for p in walk.lost),
        bytes_lost=sum(p.size for p in walk.lost),
        messages_lost=walk.messages_lost,
        messages_total=walk.total_messages,
        damaged=walk.damaged,
    )
    return out
