"""A damaged recording (one flipped bit in a chunk, with and without its footer): --repair and replay skip the
corrupt chunk and keep the rest; the bad command lines of vbm-replay are one line each."""

import io
import json

import pytest
from typer.testing import CliRunner

from vbm.logs.replay import replay
from vbm.logs.replay_cli import app as replay_app


@pytest.fixture(scope="module")
def chunked(tmp_path_factory):
    """A vbm-run recording (3 episodes) in small chunks (4 KiB), so that it has many."""
    from vbm.execution.run_cli import app

    tmp = tmp_path_factory.mktemp("dmg")
    cfg = tmp / "small_chunks.yaml"
    cfg.write_text("record:\n  chunk_size: 4096\n")
    path = tmp / "run.mcap"
    args = ["--episodes", "3", "--seed", "5", "--record", str(path), "--config", str(cfg), "--quiet"]
    res = CliRunner().invoke(app, args)
    assert res.exit_code == 0, res.output
    assert len(_chunks(path)) >= 8
    return path


def _chunks(path):
    """The chunk index, in file order."""
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        return sorted(make_reader(f).get_summary().chunk_indexes, key=lambda c: c.chunk_start_offset)


def _chunk_records(data: bytes, ci) -> list:
    """The records inside one chunk of an intact file (the mcap library's own reader, CRC checked)."""
    from mcap.data_stream import ReadDataStream
    from mcap.records import Chunk
    from mcap.stream_reader import breakup_chunk

    body = data[ci.chunk_start_offset + 9 : ci.chunk_start_offset + ci.chunk_length]
    return breakup_chunk(Chunk.read(ReadDataStream(io.BytesIO(body))), validate_crc=True)


def _data_start(ci) -> int:
    """Where a chunk's compressed data begins (record header, 4 numbers, the compression name, a length)."""
    return ci.chunk_start_offset + 9 + 8 + 8 + 8 + 4 + 4 + len(ci.compression) + 8


def _messages(path) -> list[tuple]:
    """Every message of a valid file, by the mcap library's indexed reader: (topic, log time, data)."""
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        return sorted((ch.topic, m.log_time, m.data) for _, ch, m in make_reader(f).iter_messages())


def _flip(data: bytes, ci) -> bytearray:
    """One bit flipped in the middle of a chunk's compressed data."""
    bad = bytearray(data)
    bad[_data_start(ci) + ci.compressed_size // 2] ^= 0x10
    return bad


def _no_footer(data: bytes, chunks) -> bytes:
    """The file cut after its last chunk and that chunk's message indexes: no summary, no footer."""
    last = chunks[-1]
    return data[: last.chunk_start_offset + last.chunk_length + last.message_index_length]


def _expected(data: bytes, chunks, k: int, summary: bool) -> list[tuple]:
    """The intact file's messages less those of chunk ``k`` (1-based), and, without a summary to take channel
    definitions from, less the messages on channels that only chunk ``k`` defined."""
    from mcap.records import Channel, Message

    inner = _chunk_records(data, chunks[k - 1])
    defined = {r.id for r in inner if isinstance(r, Channel)}
    names = _topics(data, chunks)
    out = []
    for i, ci in enumerate(chunks):
        if i != k - 1:
            for r in _chunk_records(data, ci):
                if isinstance(r, Message) and (summary or r.channel_id not in defined):
                    out.append((names[r.channel_id], r.log_time, r.data))
    return sorted(out)


def _topics(data: bytes, chunks) -> dict[int, str]:
    """Channel id -> topic, from the channel records inside the chunks of an intact file."""
    from mcap.records import Channel

    names = {}
    for ci in chunks:
        names |= {r.id: r.topic for r in _chunk_records(data, ci) if isinstance(r, Channel)}
    return names


def _repair(src, dst, tmp_path):
    rep_json = tmp_path / (dst.stem + ".json")
    res = CliRunner().invoke(replay_app, [str(src), "--repair", str(dst), "--json", str(rep_json)])
    assert res.exception is None or isinstance(res.exception, SystemExit), res.exception
    return res, json.loads(rep_json.read_text())


def test_an_intact_chunked_recording_repairs_with_everything_kept(chunked, tmp_path):
    res, rep = _repair(chunked, tmp_path / "same.mcap", tmp_path)
    assert res.exit_code == 0 and "was complete" in res.output and not rep["lost"] and not rep["damaged"]
    assert rep["messages"] == rep["messages_total"] == len(_messages(chunked))
    assert _messages(tmp_path / "same.mcap") == _messages(chunked)


def test_one_flipped_bit_loses_one_chunk_not_the_rest(chunked, tmp_path):
    data = chunked.read_bytes()
    chunks = _chunks(chunked)
    intact = _messages(chunked)
    bad = tmp_path / "flipped.mcap"
    bad.write_bytes(bytes(_flip(data, chunks[1])))
    fixed = tmp_path / "fixed.mcap"
    res, rep = _repair(bad, fixed, tmp_path)
    assert res.exit_code == 1, res.output  # something was dropped
    assert "chunk 2 at byte" in res.output and "skipped" in res.output and "Traceback" not in res.output
    kept = _messages(fixed)  # the repaired file reads with the mcap library's indexed reader
    assert len(kept) >= 0.9 * len(intact)
    assert kept == _expected(data, chunks, 2, summary=True)  # exactly chunk 2's messages are missing
    lost = len(intact) - len(kept)
    assert rep["chunks_lost"] == 1 and rep["messages_lost"] == lost and rep["messages_total"] == len(intact)
    assert f"{len(kept)} of {len(intact)} messages" in res.output and f"{lost} messages" in res.output

    # replay of the damaged file: the decisions whose records are intact replay, the skipped chunk is named
    whole = replay(chunked)
    got = replay(bad)
    assert len(got["lost"]) == 1 and "chunk 2 at byte" in got["lost"][0] and got["chunks_lost"] == 1
    assert got["messages"] == len(kept) and got["stopped"] is None
    affected = _episodes_in_chunk(data, chunks[1], whole)
    by_ep = {r["episode"]: r for r in got["results"]}
    for ep in range(whole["decisions"]):
        if ep not in affected:
            assert by_ep[ep]["match"], by_ep[ep]
    assert got["matched"] == whole["decisions"] - len(affected)
    res = CliRunner().invoke(replay_app, [str(bad), "--check"])
    assert res.exit_code == 1 and "chunk 2 at byte" in res.output and "Traceback" not in res.output


def _episodes_in_chunk(data: bytes, ci, whole: dict) -> set[int]:
    """Episodes with a planning input or a decision in chunk ``ci`` (their replay needs it)."""
    from foxglove_schemas_protobuf.RawImage_pb2 import RawImage
    from mcap.records import Message

    from vbm.logs.replay import read_recording

    rec = read_recording(whole["file"])
    stamps = {int(d["ortho_stamp_ns"]): ep for ep, d in rec.inputs.items()}
    names = _topics(data, _chunks(whole["file"]))
    out = set()
    for r in _chunk_records(data, ci):
        if not isinstance(r, Message):
            continue
        topic = names[r.channel_id]
        if topic in ("/vbm/plan_inputs", "/vbm/decision"):
            out.add(int(json.loads(r.data)["episode"]))
        elif topic.startswith("/ortho/"):
            if topic.rsplit("/", 1)[1] in ("rgb", "height", "known"):
                m = RawImage.FromString(r.data)
                stamp = m.timestamp.seconds * 1_000_000_000 + m.timestamp.nanos
                if stamp in stamps:
                    out.add(stamps[stamp])
    return out


def test_a_flipped_bit_in_a_torn_recording(chunked, tmp_path):
    """No footer, no summary: the lost chunk is skipped by its own (sound) header; its messages are lost, and
    so are the messages on channels only it defined (there is no summary to take them from, and the report
    says so)."""
    from mcap.records import Channel

    data = chunked.read_bytes()
    chunks = _chunks(chunked)
    intact = _messages(chunked)
    torn = tmp_path / "torn.mcap"
    torn.write_bytes(_no_footer(bytes(_flip(data, chunks[1])), chunks))
    fixed = tmp_path / "torn_fixed.mcap"
    res, rep = _repair(torn, fixed, tmp_path)
    assert res.exit_code == 1 and "was torn" in res.output and "chunk 2 at byte" in res.output, res.output
    assert _messages(fixed) == _expected(data, chunks, 2, summary=False)
    defines = {r.id for r in _chunk_records(data, chunks[1]) if isinstance(r, Channel)}
    if defines:
        assert "whose definition was lost" in res.output
    assert rep["messages_total"] is None and not rep["complete"]

    # a chunk that defines no channel: >= 90 % kept, exactly that chunk's messages lost
    k = next(
        i + 1
        for i, ci in enumerate(chunks)
        if i >= 1 and not any(isinstance(r, Channel) for r in _chunk_records(data, ci))
    )
    torn.write_bytes(_no_footer(bytes(_flip(data, chunks[k - 1])), chunks))
    res, rep = _repair(torn, fixed, tmp_path)
    assert res.exit_code == 1 and f"chunk {k} at byte" in res.output, res.output
    kept = _messages(fixed)
    assert kept == _expected(data, chunks, k, summary=False) and len(kept) >= 0.9 * len(intact)
    assert rep["messages_lost"] == len(intact) - len(kept)  # counted from the message indexes after the chunk

    got = replay(torn)
    assert got["stopped"] and "without a footer" in got["stopped"] and got["messages"] == len(kept)
    assert len(got["lost"]) == 1 and f"chunk {k} at byte" in got["lost"][0]
    whole = replay(chunked)
    affected = _episodes_in_chunk(data, chunks[k - 1], whole)
    assert got["matched"] == whole["decisions"] - len(affected)


@pytest.mark.parametrize("summary", [True, False], ids=["indexed", "torn"])
def test_a_broken_chunk_header_resumes_at_the_next_chunk(chunked, tmp_path, summary):
    """The chunk's record length itself is damaged: with the summary intact, reading resumes where the chunk
    index puts the next chunk; without it, at the next chunk record found by scanning (opcode 0x06, a
    plausible length, a consistent header, data whose decompression and CRC check out)."""
    data = chunked.read_bytes()
    chunks = _chunks(chunked)
    bad = bytearray(data)
    bad[chunks[1].chunk_start_offset + 1 + 5] ^= 0x01  # the length's 6th byte: 2**40 bytes more, past the end
    if not summary:
        bad = bytearray(_no_footer(bytes(bad), chunks))
    path = tmp_path / "header.mcap"
    path.write_bytes(bytes(bad))
    fixed = tmp_path / "header_fixed.mcap"
    res, rep = _repair(path, fixed, tmp_path)
    assert res.exit_code == 1 and "Traceback" not in res.output, res.output
    assert _messages(fixed) == _expected(data, chunks, 2, summary=summary)
    (part,) = rep["lost"][:1]
    assert f"at byte {chunks[1].chunk_start_offset} " in part
    assert rep["bytes_lost"] == chunks[2].chunk_start_offset - chunks[1].chunk_start_offset  # up to chunk 3
    assert replay(path)["lost"]


def test_bad_command_lines_are_one_line_each(chunked, tmp_path):
    def one_line(args, *want):
        res = CliRunner().invoke(replay_app, args)
        assert res.exit_code == 2, (args, res.output)
        assert res.exception is None or isinstance(res.exception, SystemExit), (args, res.exception)
        out = res.output.strip()
        assert "\n" not in out and "Traceback" not in out, (args, out)
        for w in want:
            assert w in out, (args, out)
        return out

    one_line([str(chunked), "--export-ros2", "/proc/x"], "--export-ros2", "/proc/x")
    assert not (tmp_path / "bag").exists()
    one_line([str(chunked), "--export-ros2", str(tmp_path / "bag"), "--repair", str(tmp_path / "r.mcap")], "one of")
    assert not (tmp_path / "bag").exists() and not (tmp_path / "r.mcap").exists()
    out = one_line(["/dev/zero"], "not an MCAP recording")
    assert "no such file" not in out
    one_line([str(tmp_path)], "folder")
    one_line([str(tmp_path / "missing.mcap")], "no such file")
    one_line(["/dev/zero", "--repair", str(tmp_path / "r.mcap")], "not an MCAP recording")
    one_line(["/dev/zero", "--export-ros2", str(tmp_path / "bag")], "not an MCAP recording")
    one_line([str(chunked), "--check", "--repair", str(tmp_path / "r.mcap")], "--check")


def test_damage_outside_the_chunks_shows_in_the_data_crc(chunked, tmp_path):
    """The repaired file carries a data-section CRC; a flipped bit in a metadata record (outside every chunk,
    so no chunk CRC covers it) then makes --repair and replay --check fail, with a line saying why."""
    from mcap.reader import make_reader

    fixed = tmp_path / "crc.mcap"
    res, _ = _repair(chunked, fixed, tmp_path)
    assert res.exit_code == 0
    with open(fixed, "rb") as f:
        meta = make_reader(f).get_summary().metadata_indexes
    versions = next(m for m in meta if m.name == "versions")
    bad = bytearray(fixed.read_bytes())
    bad[versions.offset + versions.length - 3] ^= 0x01  # a letter in the last value: still valid metadata
    damaged = tmp_path / "crc_bad.mcap"
    damaged.write_bytes(bytes(bad))
    res, rep = _repair(damaged, tmp_path / "crc_fixed.mcap", tmp_path)
    assert res.exit_code == 1 and "CRC does not match" in res.output and rep["messages"] == rep["messages_total"]
    res = CliRunner().invoke(replay_app, [str(damaged), "--check"])
    assert res.exit_code == 1 and "CRC does not match" in res.output, res.output
