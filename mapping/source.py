"""The map-source contract: where the ortho map of one decision comes from.

A **map source** (:class:`MapSource`) turns the room into a :class:`MapFrame` (ortho map + per-stage
timings + optionally the raw camera frames it was made from). Sources are registered by name
(:mod:`vbm.common.registry`); the live loop only sees this protocol. A **map replayer** re-makes the map
from recorded frames (``vbm-replay``).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

from vbm.mapping.orthomap import OrthoMap


class MapSourceError(RuntimeError):
    """The source could not make a map this time (no camera answered, nothing usable): the loop records the
    decision as ``no_map`` and goes on."""


@dataclass
class MapFrame:
    """What a map source delivers for one decision.

    Attributes:
        ortho: the ortho map the planner sees.
        timings: seconds per stage of the source, in order (e.g. ``{"map": 0.02}`` or
            ``{"capture": .., "average": .., "fuse": .., "project": ..}``).
        source: the source's label (written to logs and JSON).
        frames: optional raw inputs (camera frames) for the recorder, ``[{"camera", "rgb", "depth", "K",
            "T_world_camera", "stamp_ns"}]``.
        t_last_input: ``time.perf_counter()`` when the last raw input (camera frame) came in; the loop's
            end-to-end latency counts from it (None: from the end of :meth:`MapSource.capture`).
    """

    ortho: OrthoMap
    timings: dict[str, float]
    source: str
    frames: list[dict] = field(default_factory=list)
    t_last_input: float | None = None


@runtime_checkable
class MapSource(Protocol):
    name: str
    label: str

    def capture(self) -> MapFrame:
        """The map of now (raises :class:`MapSourceError` when none can be made this time).

        A source that talks to devices over the network may also have ``attach(session, keys, run)``,
        called by ``vbm-run`` with the planner's zenoh session, the key layout and the run settings."""

    def close(self) -> None: ...
