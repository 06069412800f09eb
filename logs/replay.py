"""Offline replay of an MCAP recording: re-run the planner on the recorded inputs, compare every decision.

The file is read sequentially (no index needed), so a recording whose writer crashed (no summary, or a
torn last chunk) is replayed up to the last whole chunk, and the report says where reading stopped.

Inputs per decision (see :mod:`vbm.logs.recorder`): ``/vbm/plan_inputs`` (robot pose, scene, planner, workspace)
and the ortho images with that stamp (``/ortho/rgb``, ``/ortho/height``, ``/ortho/known``, exact). For the
``sim-ortho`` map source the recorded ortho map *is* the source's output, so replay starts at planning.
A map source that records camera frames (``MapFrame.frames``) and has a map replayer of its name in
:mod:`vbm.common.registry` gets its mapping re-run from the recorded frames: the re-made map is compared
with the recorded one (exactly) and planning runs on the re-made map.
A decision matches when the method, the candidate count and every candidate's pose, grid index and score
are equal (exact float equality).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from vbm.common import registry
from vbm.common.config import Config, ConfigError, validate
from vbm.common.workspace import Workspace
from vbm.mapping.orthomap import OrthoMap
from vbm.policy.planner import PlanInputs

MAGIC = b"\x89MCAP0\r\n"


class ReplayError(RuntimeError):
    """The file cannot be replayed at all (missing, not MCAP, nothing readable); the text says why."""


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
    stopped: str | None = None  # why reading stopped early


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


IMAGE_TOPICS = tuple(f"{p}/{n}" for p in ("/ortho", "/ortho/detail") for n in ("rgb", "height", "known"))


def read_recording(path: Path | str) -> Recording:
    """Read a recording sequentially; never raises on a torn file (see :attr:`Recording.stopped`).

    Raises:
        ReplayError: the file is missing, empty, or not an MCAP file.
    """
    from mcap.records import Channel, Chunk, Footer, Message, Metadata, Schema
    from mcap.stream_reader import StreamReader

    path = Path(path)
    if not path.is_file():
        raise ReplayError(f"{path}: no such file")
    size = path.stat().st_size
    with open(path, "rb") as f:
        head = f.read(len(MAGIC))
    if len(head) < len(MAGIC) or head != MAGIC:
        raise ReplayError(f"{path}: not an MCAP file ({size} bytes, no MCAP magic at the start)")
    rec = Recording(path)
    channels: dict[int, Channel] = {}
    schemas: dict[int, Schema] = {}
    with open(path, "rb") as f:
        reader = StreamReader(f, validate_crcs=True, record_size_limit=size + 1)
        try:
            for r in reader.records:
                if isinstance(r, Schema):
                    schemas[r.id] = r
                elif isinstance(r, Channel):
                    channels[r.id] = r
                elif isinstance(r, Metadata):
                    if r.name == "config":
                        try:
                            rec.config = json.loads(r.metadata.get("json", "null"))
                        except (ValueError, RecursionError) as exc:
                            rec.skipped.append(
                                f"metadata 'config' is not valid JSON ({exc.__class__.__name__}); ignored"
                            )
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
                elif isinstance(r, Footer):
                    rec.complete = True
                elif isinstance(r, Chunk):  # not emitted (emit_chunks=False); kept for clarity
                    pass
        except Exception as exc:  # noqa: BLE001 - a torn or corrupt file: keep what was read, say where
            from mcap.exceptions import EndOfFile, RecordLengthLimitExceeded

            where = f"after {rec.messages} messages (near byte {f.tell()} of {size})"
            if isinstance(exc, EndOfFile):
                rec.stopped = f"the file ends without a footer (recorder did not finish, or file cut), stopped {where}"
            elif isinstance(exc, RecordLengthLimitExceeded):
                rec.stopped = f"file truncated inside a record, stopped {where}"
            else:
                rec.stopped = f"corrupt data, stopped {where}: {exc.__class__.__name__}: {exc}"
    if rec.messages == 0 and rec.stopped:
        raise ReplayError(f"{path}: nothing readable ({rec.stopped})")
    ours = rec.config is not None or any(t.startswith("/vbm/") for t in rec.topics)
    if not ours:
        what = ", ".join(sorted(rec.topics)[:5]) or "no messages"
        raise ReplayError(f"{path}: not a recording of this stack (no vbm config and no /vbm/ topics; has {what})")
    if not rec.complete and rec.stopped is None:
        rec.stopped = "the file ends without a footer (the recorder did not finish)"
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

        f["K"] = np.asarray(CameraCalibration.FromString(data).K, dtype=np.float64).reshape(3, 3)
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
    om = OrthoMap(**layers("/ortho"), workspace=Workspace(**d["workspace"]), detail=detail)
    return PlanInputs(om, tuple(float(v) for v in d["robot_pose"]), d.get("scene") or None)


MAP_LAYERS = ("rgb", "height", "known")


def same_map(a: OrthoMap, b: OrthoMap) -> bool:
    """Two ortho maps are identical, their detail crops included (layers bit for bit, same workspaces)."""
    if a.workspace != b.workspace or not all(np.array_equal(getattr(a, n), getattr(b, n)) for n in MAP_LAYERS):
        return False
    if (a.detail is None) != (b.detail is None):
        return False
    return a.detail is None or same_map(a.detail, b.detail)


def recorded_tree(rec: Recording) -> Config:
    """The config tree the recording was made with (its ``tree``; a recording from before the tree was stored
    ran on the defaults of every section it does not name)."""
    meta = rec.config or {}
    try:
        return validate(Config, meta.get("tree") or {"workspace": meta.get("workspace") or {}}, "the recording's tree")
    except ConfigError as exc:
        raise ReplayError(str(exc)) from None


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
    """Differences between two decisions (empty: identical)."""
    diffs = []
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
    results = []
    for ep in sorted(rec.decisions):
        recorded = rec.decisions[ep]
        item = {"episode": ep, "match": False}
        if ep not in rec.inputs:
            item["error"] = "the decision's inputs are missing"
            results.append(item)
            continue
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
            plan = planners[name].plan(inputs, int(d["n_candidates"]))
        except (ReplayError, ValueError, KeyError, TypeError, AttributeError, IndexError) as exc:
            item["error"] = (
                f"{exc.__class__.__name__}: {str(exc)[:200]}" if not isinstance(exc, ReplayError) else str(exc)
            )
            results.append(item)
            continue
        diffs = compare(recorded, plan.decision())
        if item.get("map_match") is False:
            diffs.insert(0, "ortho map: the map re-made from the recorded camera frames differs from the recorded one")
        item.update(match=not diffs, diffs=diffs[:5], chosen=plan.chosen, planner=d.get("planner_label", name))
        results.append(item)
    n = len(results)
    matched = sum(r["match"] for r in results)
    remapped = [r for r in results if "map_match" in r]
    # an episode that started (or has inputs) but has no decision is missing one, unless the loop recorded
    # that there was nothing to decide on (no map, or no plan possible on it)
    undecidable = {ep for ep, o in rec.outcomes.items() if o.get("outcome") in ("no_map", "no_plan")}
    incomplete = sorted((set(rec.inputs) | rec.started) - set(rec.decisions) - undecidable)
    return {
        "file": str(rec.path),
        "complete": rec.complete,
        "stopped": rec.stopped,
        "skipped": rec.skipped,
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
