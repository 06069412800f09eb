"""Cameras on zenoh: a camera process serves its frames and averaged views; the planner asks for views.

Keys (:class:`vbm.common.keys.Keys`), for a camera ``NAME``:

* ``NAME/color/image_raw``, ``NAME/depth/image_raw`` (``sensor_msgs/Image``, rgb8 and 32FC1 m or 16UC1 mm),
  ``NAME/color/camera_info`` (``sensor_msgs/CameraInfo``): the preview stream, CDR (:mod:`vbm.common.rosmsg`), on
  the keys zenoh-bridge-ros2dds gives the ROS 2 topics ``/NAME/color/image_raw`` etc. (or on another
  :class:`~vbm.common.keys.CameraTopics` layout);
* ``vbm/cams/NAME/view`` (queryable, ``?n=50``): **one averaged view of n frames**, computed next to the
  camera (:func:`vbm.mapping.average.average_source`). The reply is four samples on the same key, told apart
  by their attachment: ``color`` (rgb8), ``depth`` (32FC1 m, 0 invalid), ``count`` (mono16 samples kept per
  pixel) and ``camera_info``. Averaging next to the camera is what makes 8 cameras fit a gigabit link
  (raw 30 fps streams would need ~370 MB/s);
* ``vbm/cams/NAME/alive``: liveliness token while the camera process runs.

:class:`CameraServer` serves any :class:`vbm.common.camera.CameraSource` (a RealSense, an Orbbec, a
simulated camera). :func:`request_views` asks many cameras at once and waits for all of them in parallel.
A camera that offers only the topics (an official ROS 2 driver behind zenoh-bridge-ros2dds: no liveliness
token, no view queryable) is averaged on the planner's side from its topics (:func:`average_topics`), on the keys of
its layout (``realsense2_camera``, ``orbbec_camera`` or templates: :func:`vbm.common.keys.camera_layout`), each depth
frame paired with the colour frame of the nearest header stamp within a slop (:class:`StampSync`); unpaired frames
are dropped and counted (:class:`SyncStats`).
"""

from __future__ import annotations

import copy
import logging
import queue
import threading
import time
from collections import deque
from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np

from vbm.common.camera import CameraError, RGBDFrame
from vbm.common.frames import camera_frame
from vbm.common.keys import CAMERA_TOPICS, DEFAULT_CAMERA_TOPICS, CameraTopics, Keys
from vbm.common.rosmsg import (
    WireError,
    decode_camera_info,
    decode_image,
    encode_camera_info,
    encode_image,
)
from vbm.mapping.average import AveragedView, ViewAverager, average_source

log = logging.getLogger(__name__)
PARTS = ("color", "depth", "count", "camera_info")
MAX_VIEW_FRAMES = 600  # 20 s of a 30 fps camera: a request for more is refused
DEFAULT_SYNC_SLOP_S = 0.02  # the default of cameras.sync_slop_s


def parse_n(parameters: str, default: int) -> int:
    """``n`` of a view query's parameters (``"n=50"``), checked: 1 <= n <= MAX_VIEW_FRAMES."""
    for part in str(parameters or "").split(";"):
        key, _, value = part.partition("=")
        if key.strip() == "n":
            try:
                n = int(value)
            except ValueError:
                raise ValueError(f"view query: n={value!r} is not an integer") from None
            if not 1 <= n <= MAX_VIEW_FRAMES:
                raise ValueError(f"view query: n must be in 1..{MAX_VIEW_FRAMES}, got {n}")
            return n
    return default


class CameraServer:
    """Serves one camera on zenoh (see module doc). ``start()`` / ``stop()`` (or ``with``).

    Args:
        session: an open zenoh session.
        keys: the key layout (namespace).
        source: the camera (``id``, ``intrinsics``, ``frames(n)``, ``close()``).
        preview_hz: rate of the preview stream (0: none).
        default_n: frames per view when the query gives no ``n``.
        depth_encoding: ``32FC1`` (metres) or ``16UC1`` (millimetres) for the preview's depth.
        topics: the preview's keys (None: ``NAME/color/image_raw`` ...; a driver's layout to stand in for it).
        driver: stand in for an official ROS 2 driver: no view queryable and no liveliness token, every frame
            of the source published on ``topics`` at the source's own rate (``preview_hz`` is not used), depth
            in ``depth_encoding`` (16UC1 mm as realsense2_camera's aligned depth).
    """

    def __init__(
        self,
        session,
        keys: Keys,
        source,
        preview_hz: float = 2.0,
        default_n: int = 50,
        depth_encoding: str = "32FC1",
        topics: CameraTopics | None = None,
        driver: bool = False,
    ):
        self.session, self.keys, self.source, self.driver = session, keys, source, driver
        preview_hz = 0.0 if driver else preview_hz
        self.name = keys.check_camera(source.id)
        self.preview_hz, self.default_n, self.depth_encoding = preview_hz, default_n, depth_encoding
        self.frame_id = camera_frame(self.name)
        self._lock = threading.Lock()  # one reader of the device at a time: views and preview
        self._q: queue.Queue = queue.Queue()
        self._stop = threading.Event()
        self._threads = [threading.Thread(target=self._serve, name=f"cam-{self.name}", daemon=True)]
        if driver:
            self._threads = [threading.Thread(target=self._stream, name=f"cam-{self.name}-drv", daemon=True)]
        elif preview_hz > 0:
            self._threads.append(threading.Thread(target=self._preview, name=f"cam-{self.name}-pv", daemon=True))
        self._pubs = {t: session.declare_publisher(keys.cam_topic(self.name, t, topics)) for t in CAMERA_TOPICS}
        self._token = None
        self._queryable = None
        self.views_served = 0
        self._preview_failed = False

    def start(self) -> CameraServer:
        for t in self._threads:
            t.start()
        if not self.driver:  # an official driver has neither
            self._queryable = self.session.declare_queryable(self.keys.cam_view(self.name), self._q.put)
            self._token = self.session.liveliness().declare_token(self.keys.cam_alive(self.name))
        return self

    def stop(self) -> None:
        self._stop.set()
        self._q.put(None)
        for ent in (self._token, self._queryable):  # no new requests, and no longer announced
            if ent is not None:
                try:
                    ent.undeclare()
                except Exception:  # noqa: BLE001 - the session may be closed already
                    pass
        for t in self._threads:
            t.join(5.0)
        for pub in self._pubs.values():  # after the preview thread has stopped using them
            try:
                pub.undeclare()
            except Exception:  # noqa: BLE001
                pass

    def __enter__(self) -> CameraServer:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    # ------------------------------------------------------------------------------ views
    def _serve(self) -> None:
        while not self._stop.is_set():
            query = self._q.get()
            if query is None:
                return
            try:
                n = parse_n(query.parameters, self.default_n)
                with self._lock:
                    view = average_source(self.source, n)
                stamp, fid = int(view.stamp * 1e9), self.frame_id
                key = self.keys.cam_view(self.name)
                count = np.minimum(view.count, 65535).astype(np.uint16)
                parts = {
                    "color": encode_image(view.rgb, "rgb8", stamp, fid),
                    "depth": encode_image(view.depth, "32FC1", stamp, fid),
                    "count": encode_image(count, "mono16", stamp, fid),
                    "camera_info": encode_camera_info(view.intrinsics, stamp, fid),
                }
                for part, payload in parts.items():
                    query.reply(key, payload, attachment=part.encode())
                self.views_served += 1
            except (ValueError, CameraError, WireError) as exc:
                query.reply_err(str(exc).encode())
            except Exception as exc:  # noqa: BLE001 - the camera process must stay up
                log.exception("camera %s: view failed", self.name)
                query.reply_err(f"{exc.__class__.__name__}: {exc}".encode())
            finally:
                query.drop()

    # ------------------------------------------------------------------------------ driver stand-in
    def _stream(self) -> None:
        """Every frame the source gives, as it gives them (``driver``), until stopped."""
        while not self._stop.is_set():
            try:
                for frame in self.source.frames(1):  # one at a time: a source that re-renders (a new room) at once
                    if self._stop.is_set():
                        return
                    self._publish(frame)
            except (ValueError, CameraError) as exc:  # nothing to see yet (no room loaded): try again shortly
                log.debug("camera %s: no frame: %s", self.name, exc)
                self._stop.wait(0.2)
            except Exception:  # noqa: BLE001 - a bad frame must not end the stream
                if not self._preview_failed:
                    log.exception("camera %s: frame failed (logged once)", self.name)
                self._preview_failed = True
                self._stop.wait(0.2)

    def _publish(self, frame) -> None:
        stamp = int(frame.stamp * 1e9)
        depth = frame.depth
        if self.depth_encoding == "16UC1":
            depth = np.round(np.nan_to_num(depth) * 1000.0).clip(0, 65535).astype(np.uint16)
        self._pubs["color"].put(encode_image(frame.rgb, "rgb8", stamp, self.frame_id))
        self._pubs["depth"].put(encode_image(depth, self.depth_encoding, stamp, self.frame_id))
        self._pubs["info"].put(encode_camera_info(self.source.intrinsics, stamp, self.frame_id))

    # ------------------------------------------------------------------------------ preview
    def _preview(self) -> None:
        period = 1.0 / self.preview_hz
        while not self._stop.wait(period):
            try:
                with self._lock:
                    frame = next(iter(self.source.frames(1)))
                self._publish(frame)
            except StopIteration:
                return
            except (ValueError, CameraError) as exc:  # not ready (e.g. nothing to see yet): try again next tick
                log.debug("camera %s: no preview frame: %s", self.name, exc)
            except Exception:  # noqa: BLE001 - a bad frame must not end the preview
                if not self._preview_failed:
                    log.exception("camera %s: preview frame failed (logged once)", self.name)
                self._preview_failed = True


# ---------------------------------------------------------------------------------- client side
@dataclass
class ViewReply:
    """What one camera answered: a view, or why not."""

    camera: str
    view: AveragedView | None
    error: str | None
    wait_s: float
    sync: SyncStats | None = None  # colour-depth pairing, for a camera averaged from its topics


def _decode_view(camera: str, parts: dict[str, bytes]) -> AveragedView:
    missing = [p for p in PARTS if p not in parts]
    if missing:
        raise WireError(f"{camera}: the view reply lacks {', '.join(missing)}")
    intr = decode_camera_info(parts["camera_info"], camera)
    rgb, _, stamp = decode_image(parts["color"], camera)
    depth, enc, _ = decode_image(parts["depth"], camera)
    count, _, _ = decode_image(parts["count"], camera)
    if enc == "16UC1":
        depth = depth.astype(np.float32) / np.float32(1000.0)
    for what, a in (("color", rgb), ("depth", depth), ("count", count)):
        if a.shape[:2] != intr.shape:
            raise WireError(
                f"{camera}: {what} image is {a.shape[1]} x {a.shape[0]}, camera_info says {intr.width} x {intr.height}"
            )
    if depth.dtype != np.float32 or rgb.ndim != 3:
        raise WireError(f"{camera}: the view must be rgb8 colour and 32FC1 or 16UC1 depth")
    depth = np.where(np.isfinite(depth) & (depth > 0), depth, np.float32(0.0)).astype(np.float32)
    n = int(count.max()) if count.size else 0
    return AveragedView(
        camera, intr, depth, rgb, count.astype(np.int32), np.zeros_like(depth), n_frames=n, stamp=stamp / 1e9
    )


def cameras_alive(session, keys: Keys, timeout: float = 1.0) -> set[str]:
    """Names of the camera processes whose liveliness token ``<ns>/cams/NAME/alive`` is up (ours serve the
    view queryable; a bridged ROS 2 driver has no token)."""
    prefix = f"{keys.namespace}/cams/"
    out = set()
    for reply in session.liveliness().get(keys.all_cams_alive, timeout=timeout):
        if reply.ok is not None:
            key = str(reply.ok.key_expr)
            if key.startswith(prefix) and key.endswith("/alive"):
                out.add(key[len(prefix) : -len("/alive")])
    return out


@dataclass
class SyncStats:
    """How one camera's colour and depth frames paired (:class:`StampSync`).

    Attributes:
        slop_s: the largest stamp difference of a pair, s.
        received: frames per stream (``color``, ``depth``).
        paired: pairs made.
        dropped: unpaired frames per stream: no partner within the slop, a closer frame took the partner, a
            repeated stamp, the stamps went backwards (a driver restart, a bag looping), or the queue overflowed.
        nearest_s: the smallest |colour - depth| stamp difference seen, s (None: never both streams).
        resets: times a stream's stamps went backwards (both queues dropped).
    """

    slop_s: float
    received: dict[str, int] = field(default_factory=lambda: {"color": 0, "depth": 0})
    paired: int = 0
    dropped: dict[str, int] = field(default_factory=lambda: {"color": 0, "depth": 0})
    nearest_s: float | None = None
    resets: int = 0

    @property
    def unpaired(self) -> int:
        return sum(self.dropped.values())


class TopicsError(WireError):
    """A camera's topics gave no view; ``sync`` says how its frames paired (None: it failed before pairing)."""

    def __init__(self, message: str, sync: SyncStats | None = None):
        super().__init__(message)
        self.sync = sync


class StampSync:
    """Pairs colour and depth frames by header stamps (approximate time): a colour frame and a depth frame pair when
    each is the other's nearest in stamp and they are at most ``slop_s`` apart; every other frame is dropped and
    counted (:class:`SyncStats`). Needs each stream's stamps to increase (a stream that goes back resets both).

    The decision for the earliest queued frame waits for the next frame of its stream (it could be nearer to the
    partner), so a pair comes out one frame period late; the pairs do not depend on how the two streams interleave
    on arrival. Not thread-safe: the caller serialises :meth:`add`.

    Args:
        slop_s: the largest stamp difference of a pair, s (``cameras.sync_slop_s``).
        max_queue: frames kept per stream while waiting for the other (the oldest is dropped beyond).
    """

    STREAMS = ("color", "depth")

    def __init__(self, slop_s: float = DEFAULT_SYNC_SLOP_S, max_queue: int = 30):
        if not slop_s > 0:
            raise ValueError(f"sync slop must be > 0 s, got {slop_s}")
        self.slop_ns = int(round(slop_s * 1e9))
        self.max_queue = max_queue
        self.stats = SyncStats(slop_s)
        self._q: dict[str, deque] = {s: deque() for s in self.STREAMS}
        self._last: dict[str, int | None] = {s: None for s in self.STREAMS}

    def add(self, stream: str, stamp_ns: int, item) -> list[tuple]:
        """Queue one frame of ``stream`` (``color`` or ``depth``) stamped ``stamp_ns`` (header stamp, ns).

        Returns:
            the pairs this frame completes: ``[(colour item, depth item, colour stamp_ns, depth stamp_ns)]``.
        """
        st = self.stats
        st.received[stream] += 1
        last = self._last[stream]
        if last is not None and stamp_ns <= last:
            if stamp_ns == last:  # the same frame twice
                st.dropped[stream] += 1
                return []
            st.resets += 1  # the stream went back in time: nothing queued can pair with what comes now
            for s, q in self._q.items():
                st.dropped[s] += len(q)
                q.clear()
        self._last[stream] = stamp_ns
        q = self._q[stream]
        if len(q) >= self.max_queue:
            q.popleft()
            st.dropped[stream] += 1
        q.append((stamp_ns, item))
        return self._match()

    def _match(self) -> list[tuple]:
        out = []
        qc, qd = self._q["color"], self._q["depth"]
        while qc and qd:
            first, other = ("color", "depth") if qc[0][0] <= qd[0][0] else ("depth", "color")
            qx, qo = self._q[first], self._q[other]
            (tx, x), (to, o) = qx[0], qo[0]
            gap = to - tx  # >= 0: x is the earliest queued frame; o is its nearest partner (later ones are further)
            if self.stats.nearest_s is None or gap / 1e9 < self.stats.nearest_s:
                self.stats.nearest_s = gap / 1e9
            if gap > self.slop_ns:  # no frame of the other stream can come closer to x
                qx.popleft()
                self.stats.dropped[first] += 1
                continue
            if gap > 0 and len(qx) < 2:  # x's successor may be nearer to o: wait for it
                break
            if gap > 0 and abs(qx[1][0] - to) < gap:  # o pairs better with x's successor
                qx.popleft()
                self.stats.dropped[first] += 1
                continue
            qx.popleft()
            qo.popleft()
            self.stats.paired += 1
            c, d = ((x, tx), (o, to)) if first == "color" else ((o, to), (x, tx))
            out.append((c[0], d[0], c[1], d[1]))
        return out


def average_topics(
    session,
    keys: Keys,
    camera: str,
    n: int,
    timeout: float,
    topics: CameraTopics | None = None,
    slop_s: float = DEFAULT_SYNC_SLOP_S,
) -> AveragedView:
    """One averaged view of ``n`` frames from a camera that offers only its ROS 2 topics (a driver behind
    zenoh-bridge-ros2dds), on the keys of ``topics`` (None: ``NAME/color/image_raw``, ``NAME/depth/image_raw``,
    ``NAME/color/camera_info``; a driver's layout: :func:`vbm.common.keys.camera_layout`).

    Colour (rgb8 / bgr8, (H, W, 3)) and depth (registered to colour: 16UC1 mm or 32FC1 m, (H, W), 0 / NaN invalid)
    are paired by header stamps within ``slop_s`` (:class:`StampSync`; unpaired frames are dropped, counted, and
    warned about in the view's ``warnings`` when they are more than a tenth of the pairs); the pairs are averaged
    here (:class:`vbm.mapping.average.ViewAverager`) with the first camera_info's intrinsics.

    Raises:
        WireError: within ``timeout`` s nothing on one of the three keys (named), colour and depth never paired
            (the message names the camera, the counts and the nearest stamps), depth not registered to colour
            (sizes differ), a wrong encoding, or malformed messages.
    """
    return _average_topics(session, keys, camera, n, timeout, topics, slop_s)[0]


class _TopicFrames:
    """The subscribers' side of :func:`average_topics` for one camera: decode each message (zenoh's callback
    threads), check the encodings, pair colour and depth (:class:`StampSync`, under a lock) and queue the pairs
    ``(rgb (H, W, 3) uint8, depth (H, W) float32 m, depth stamp ns)`` for the averaging thread."""

    def __init__(self, camera: str, key: dict[str, str], n: int, slop_s: float):
        self.camera, self.key = camera, key
        self.sync, self._lock = StampSync(slop_s), threading.Lock()
        self.pairs: queue.Queue = queue.Queue(maxsize=4 * n)
        self.info = None  # the first camera_info's Intrinsics
        self.error: str | None = None  # the last malformed message's reason
        self.got = dict.fromkeys(CAMERA_TOPICS, 0)  # messages per topic

    def stats(self) -> SyncStats:
        with self._lock:
            return copy.deepcopy(self.sync.stats)

    def on_info(self, smp) -> None:
        self.got["info"] += 1
        if self.info is None:
            try:
                self.info = decode_camera_info(smp.payload.to_bytes(), self.camera)
            except WireError as exc:
                self.error = str(exc)

    def on_image(self, stream: str, smp) -> None:
        self.got[stream] += 1
        try:
            img, enc, stamp = decode_image(smp.payload.to_bytes(), self.camera)
        except WireError as exc:
            self.error = str(exc)
            return
        if stream == "depth":
            if enc not in ("16UC1", "32FC1"):
                self.error = f"{self.camera}: depth on {self.key['depth']} is {enc}: it must be 16UC1 (mm) or 32FC1 (m)"
                return
            img = img.astype(np.float32) / np.float32(1000.0) if enc == "16UC1" else img
        elif img.ndim != 3:
            self.error = f"{self.camera}: colour on {self.key['color']} is {enc}: it must be rgb8 or bgr8"
            return
        with self._lock:
            done = self.sync.add(stream, stamp, img)
        for rgb, depth, _, d_stamp in done:
            try:
                self.pairs.put_nowait((rgb, depth, d_stamp))
            except queue.Full:
                pass


def _average_topics(
    session, keys: Keys, camera: str, n: int, timeout: float, topics: CameraTopics | None, slop_s: float
) -> tuple[AveragedView, SyncStats]:
    layout = topics or DEFAULT_CAMERA_TOPICS
    key = {t: keys.cam_topic(camera, t, layout) for t in CAMERA_TOPICS}
    rx = _TopicFrames(camera, key, n, slop_s)
    subs = [
        session.declare_subscriber(key["info"], rx.on_info),
        session.declare_subscriber(key["color"], lambda smp: rx.on_image("color", smp)),
        session.declare_subscriber(key["depth"], lambda smp: rx.on_image("depth", smp)),
    ]
    deadline = time.perf_counter() + timeout
    acc = None
    try:
        while acc is None or acc.n < n:
            left = deadline - time.perf_counter()
            if left <= 0:
                break
            try:
                rgb, depth, stamp = rx.pairs.get(timeout=min(left, 0.1))
            except queue.Empty:
                continue
            info = rx.info
            if info is None:
                continue
            if depth.shape != info.shape or rgb.shape[:2] != info.shape:
                raise TopicsError(
                    f"{camera}: depth {depth.shape[1]} x {depth.shape[0]} on {key['depth']}, colour "
                    f"{rgb.shape[1]} x {rgb.shape[0]}, camera_info {info.width} x {info.height}: depth must be "
                    "registered to colour (realsense2_camera: align_depth.enable:=true; orbbec_camera: "
                    "depth_registration:=true)",
                    rx.stats(),
                )
            if acc is None:
                acc = ViewAverager(camera, info, n)
            try:
                acc.add(RGBDFrame(camera, stamp / 1e9, rgb, depth))
            except CameraError as exc:
                raise TopicsError(str(exc), rx.stats()) from None
    finally:
        for s in subs:
            s.undeclare()
    stats = rx.stats()
    if acc is None or acc.n == 0:
        raise TopicsError(_why_no_view(camera, layout, rx, stats, timeout), stats)
    view = acc.result()
    log.info(
        "%s: %d colour-depth pairs (%d colour, %d depth frames dropped unpaired, slop %.0f ms)",
        camera, stats.paired, stats.dropped["color"], stats.dropped["depth"], slop_s * 1e3,
    )  # fmt: skip
    if stats.unpaired > max(2, stats.paired // 10):
        view.warnings.append(
            f"{camera}: {stats.dropped['color']} colour and {stats.dropped['depth']} depth frames had no partner "
            f"within cameras.sync_slop_s = {slop_s * 1e3:.0f} ms and were dropped ({stats.paired} pairs)"
        )
    return view, stats


def _why_no_view(camera: str, layout: CameraTopics, rx: _TopicFrames, stats: SyncStats, timeout: float) -> str:
    """One line: why the topics of ``camera`` gave no frame."""
    if rx.error:
        return f"{rx.error} (within {timeout:.1f} s)"
    names = {"info": "camera_info", "color": "colour", "depth": "depth"}
    silent = [t for t in ("info", "color", "depth") if rx.got[t] == 0]
    if silent:
        return (
            f"{camera}: no {', '.join(names[t] for t in silent)} on {', '.join(rx.key[t] for t in silent)} "
            f"(layout {layout.layout}) within {timeout:.1f} s"
        )
    if stats.paired == 0:
        gap = stats.nearest_s
        near = "" if gap is None else f", the nearest {f'{gap * 1e3:.1f} ms' if gap < 1 else f'{gap:.1f} s'} apart"
        return (
            f"{camera}: colour and depth never paired: {stats.received['color']} colour and "
            f"{stats.received['depth']} depth frames with header stamps over cameras.sync_slop_s = "
            f"{stats.slop_s * 1e3:.0f} ms apart{near} (do both streams stamp with one clock?)"
        )
    return f"{camera}: {stats.paired} colour-depth pairs but no camera_info before them within {timeout:.1f} s"


def request_views(
    session,
    keys: Keys,
    cameras: list[str],
    n: int = 50,
    timeout: float = 10.0,
    topics: bool = True,
    on_reply=None,
    unhealthy: set[str] | frozenset = frozenset(),
    grace_s: float = 0.5,
    layouts: Mapping[str, CameraTopics] | None = None,
    sync_slop_s: float = DEFAULT_SYNC_SLOP_S,
) -> dict[str, ViewReply]:
    """Ask every camera for one averaged view of ``n`` frames, all at once; wait up to ``timeout`` s in all.

    Cameras with a liveliness token get the view query; with ``topics``, the others (a bridged ROS 2 driver,
    or a camera that is offline) are averaged here from their topics (:func:`average_topics`), in parallel: on the
    keys of ``layouts[camera]`` (None or absent: ``NAME/color/image_raw`` ...), colour and depth paired by stamps
    within ``sync_slop_s`` s.
    ``on_reply(reply)`` is called as each camera's reply is in (a progress bar). Cameras in ``unhealthy``
    (they missed the last decisions) are asked too, but waited for only ``grace_s`` s after the others are
    in: a dead camera costs that, not the whole timeout; one that answers again in time is back.

    Returns:
        camera -> :class:`ViewReply` (``view`` None and ``error`` set for a camera that did not answer in
        time, answered with an error, or sent a malformed view).
    """
    t0 = time.perf_counter()
    alive = cameras_alive(session, keys, min(timeout, 1.0)) if topics else set(cameras)
    out: dict[str, ViewReply] = {}
    lock = threading.Lock()

    def finish(cam: str, view, error: str | None, sync: SyncStats | None = None) -> None:
        with lock:
            out[cam] = ViewReply(cam, view, error, time.perf_counter() - t0, sync)
        if on_reply is not None:
            on_reply(out[cam])

    def from_topics(cam: str) -> None:
        layout = (layouts or {}).get(cam) or DEFAULT_CAMERA_TOPICS
        try:
            view, stats = _average_topics(session, keys, cam, n, timeout, layout, sync_slop_s)
            finish(cam, view, None, stats)
        except WireError as exc:
            ours = layout.layout == "vbm"  # our camera processes have a view queryable; a driver never has one
            why = f"{exc} (no view queryable either: camera offline?)" if ours else str(exc)
            finish(cam, None, why, getattr(exc, "sync", None))

    def query(cam: str) -> None:
        finish(cam, *_query_view(session, keys, cam, n, timeout))

    threads = {
        c: threading.Thread(target=query if c in alive else from_topics, args=(c,), daemon=True) for c in cameras
    }
    for th in threads.values():
        th.start()
    deadline = t0 + timeout + 1.0
    for c in cameras:
        if c not in unhealthy:
            threads[c].join(max(0.0, deadline - time.perf_counter()))
    late = min(deadline, time.perf_counter() + grace_s)
    for c in cameras:
        if c in unhealthy:
            threads[c].join(max(0.0, late - time.perf_counter()))
    with lock:
        got = dict(out)
    return {c: got.get(c, ViewReply(c, None, _no_view(c, timeout, c in unhealthy, grace_s), timeout)) for c in cameras}


def _no_view(cam: str, timeout: float, unhealthy: bool, grace_s: float) -> str:
    if unhealthy:
        return f"{cam}: no view {grace_s:.1f} s after the other cameras (it missed the decisions before too)"
    return f"{cam}: no view within {timeout:.1f} s"


def _query_view(session, keys: Keys, cam: str, n: int, timeout: float) -> tuple[AveragedView | None, str | None]:
    """One camera's view queryable asked for ``n`` frames: (view, None) or (None, why not)."""
    import zenoh

    replies = session.get(
        f"{keys.cam_view(cam)}?n={int(n)}", consolidation=zenoh.ConsolidationMode.NONE, timeout=timeout
    )
    parts: dict[str, bytes] = {}
    error = None
    for reply in replies:
        if reply.ok is None:
            why = reply.err.payload.to_bytes().decode(errors="replace")
            if why.strip().lower() == "timeout":  # zenoh's own reply when the query times out
                why = f"no answer on {keys.cam_view(cam)} within {timeout:.1f} s (camera hung?)"
            error = why if why.startswith(f"{cam}: ") else f"{cam}: {why}"
            continue
        part = reply.ok.attachment.to_bytes().decode(errors="replace") if reply.ok.attachment else ""
        if part in PARTS:
            parts[part] = reply.ok.payload.to_bytes()
    if error is None and not parts:
        error = f"{cam}: no answer on {keys.cam_view(cam)} within {timeout:.1f} s (camera offline?)"
    if error is not None:
        return None, error
    try:
        return _decode_view(cam, parts), None
    except WireError as exc:
        return None, str(exc)
