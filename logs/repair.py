"""``vbm-replay FILE --repair OUT``: a torn recording (its writer killed) rewritten as a valid MCAP file.

A recording whose writer died has no summary and no footer, so ``mcap.reader.make_reader`` (and Foxglove)
cannot open it, although every finished chunk in it is intact. This reads the file sequentially, as far as
it is readable, and writes every schema, channel, metadata record and message it found into a new file with
the mcap library's own writer (chunked, indexed, with a footer). Nothing before the tear is lost.
"""

from __future__ import annotations

from pathlib import Path

from vbm.logs.replay import MAGIC


def repair_recording(src: Path | str, dst: Path | str) -> dict:
    """Copy every readable record of ``src`` into a valid MCAP file ``dst``.

    Returns:
        ``{"messages": n, "channels": n, "metadata": n, "complete": bool, "stopped": str | None}``
        (``complete``: ``src`` had its footer, so nothing needed repair).
    Raises:
        ValueError: ``src`` is missing or not an MCAP file, or ``dst`` is ``src``.
    """
    from mcap.records import Channel, Footer, Message, Metadata, Schema
    from mcap.stream_reader import StreamReader
    from mcap.writer import CompressionType, Writer

    src, dst = Path(src), Path(dst)
    if not src.is_file():
        raise ValueError(f"{src}: no such file")
    if dst.resolve() == src.resolve():
        raise ValueError("--repair needs another output file than the recording itself")
    with open(src, "rb") as f:
        if f.read(len(MAGIC)) != MAGIC:
            raise ValueError(f"{src}: not an MCAP file (no MCAP magic at the start)")
    size = src.stat().st_size
    out = {"messages": 0, "channels": 0, "metadata": 0, "complete": False, "stopped": None}
    schema_ids: dict[int, int] = {}
    channel_ids: dict[int, int] = {}
    dst.parent.mkdir(parents=True, exist_ok=True)
    with open(src, "rb") as f, open(dst, "wb") as g:
        w = Writer(g, compression=CompressionType.ZSTD)
        w.start(profile="", library="vbm-replay --repair")
        try:
            for r in StreamReader(f, validate_crcs=True, record_size_limit=size + 1).records:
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
                elif isinstance(r, Message) and r.channel_id in channel_ids:
                    w.add_message(channel_ids[r.channel_id], r.log_time, r.data, r.publish_time, r.sequence)
                    out["messages"] += 1
                elif isinstance(r, Footer):
                    out["complete"] = True
        except Exception as exc:  # noqa: BLE001 - the tear: keep everything before it
            out["stopped"] = f"{exc.__class__.__name__} after {out['messages']} messages (near byte {f.tell()})"
        w.finish()
    return out
