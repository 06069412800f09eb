"""Cameras on zenoh: a camera process serves its frames and averaged views; the planner asks for views.

Keys (:class:`vbm.common.keys.Keys`), for a camera ``NAME``:

* ``NAME/color/image_raw``, ``NAME/depth/image_raw`` (``sensor_msgs/Image``, rgb8 and 32FC1 m or 16UC1 mm),
  ``NAME/color/camera_info`` (``sensor_msgs/CameraInfo``): the preview stream, CDR (:mod:`vbm.common.rosmsg`), on
  the keys zenoh-bridge-ros2dds gives the ROS 2 topics ``/NAME/color/image_raw`` etc.;
* ``vbm/cams/NAME/view`` (queryable, ``?n=50``): **one averaged view of n frames**, computed next to the
  camera (:func:`vbm.mapping.average.average_source`). The reply is four samples on the same key, told apart
  by their attachment: ``color`` (rgb8), ``depth`` (32FC1 m, 0 invalid), ``count`` (mono16 samples kept per
  pixel) and ``camera_info``. Averaging next to the camera is what makes 8 cameras fit a gigabit link
  (raw 30 fps streams would need ~370 MB/s);
* ``vbm/cams/NAME/alive``: liveliness token while the camera process runs.

:class:`CameraServer` serves any :class:`vbm.common.camera.CameraSource` (a RealSense, an Orbbec, a
simulated camera). :func:`request_views` asks many cameras at once and waits for all of them in parallel.
A camera that offers only the topics (an official ROS 2 driver behind zenoh-bridge-ros2dds: no liveliness
token, no view queryable) is averaged on the planner's side from its topics (:func:`average_topics`).
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from dataclasses import dataclass

import numpy as np

from vbm.common.camera import CameraError, RGBDFrame
from vbm.common.keys import Keys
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
    """

    def __init__(
        self,
        session,
        keys: Keys,
        source,
        preview_hz: float = 2.0,
        default_n: int = 50,
        depth_encoding: str = "32FC1",
    ):
        self.session, self.keys, self.source = session, keys, source
        self.name = keys.check_camera(source.id)
        self.preview_hz, self.default_n, self.depth_encoding = preview_hz, default_n, depth_encoding
        self.frame_id = f"{self.name}_color_optical_frame"
        self._lock = threading.Lock()  # one reader of the device at a time: views and preview
        self._q: queue.Queue = queue.Queue()
        self._stop = threading.Event()
        self._threads = [threading.Thread(target=self._serve, name=f"cam-{self.name}", daemon=True)]
        if preview_hz > 0:
            self._threads.append(threading.Thread(target=self._preview, name=f"cam-{self.name}-pv", daemon=True))
        self._pubs = {t: session.declare_publisher(keys.cam_topic(self.name, t)) for t in ("color", "depth", "info")}
        self._token = None
        self._queryable = None
        self.views_served = 0
        self._preview_failed = False

    def start(self) -> CameraServer:
        for t in self._threads:
            t.start()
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

    # ------------------------------------------------------------------------------ preview
    def _preview(self) -> None:
        period = 1.0 / self.preview_hz
        while not self._stop.wait(period):
            try:
                with self._lock:
                    frame = next(iter(self.source.frames(1)))
                stamp = int(frame.stamp * 1e9)
                depth = frame.depth
                if self.depth_encoding == "16UC1":
                    depth = np.round(np.nan_to_num(depth) * 1000.0).clip(0, 65535).astype(np.uint16)
                self._pubs["color"].put(encode_image(frame.rgb, "rgb8", stamp, self.frame_id))
                self._pubs["depth"].put(encode_image(depth, self.depth_encoding, stamp, self.frame_id))
                self._pubs["info"].put(encode_camera_info(self.source.intrinsics, stamp, self.frame_id))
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


def average_topics(session, keys: Keys, camera: str, n: int, timeout: float) -> AveragedView:
    """One averaged view of ``n`` frames from a camera that offers only its ROS 2 topics (a driver behind
    zenoh-bridge-ros2dds): subscribe to ``NAME/color/image_raw``, ``NAME/depth/image_raw`` (registered to
    colour: ``align_depth`` in the ROS 2 drivers) and ``NAME/color/camera_info``, pair each depth image with
    the latest colour image, average here.

    Raises:
        WireError: no camera info or fewer than one frame within ``timeout`` s, or malformed messages.
    """
    state: dict = {"info": None, "rgb": None, "depth": queue.Queue(maxsize=4 * n), "error": None}

    def on_info(smp) -> None:
        if state["info"] is None:
            try:
                state["info"] = decode_camera_info(smp.payload.to_bytes(), camera)
            except WireError as exc:
                state["error"] = str(exc)

    def on_color(smp) -> None:
        try:
            state["rgb"] = decode_image(smp.payload.to_bytes(), camera)[0]
        except WireError as exc:
            state["error"] = str(exc)

    def on_depth(smp) -> None:
        try:
            d, enc, stamp = decode_image(smp.payload.to_bytes(), camera)
            state["depth"].put_nowait((d.astype(np.float32) / np.float32(1000.0) if enc == "16UC1" else d, stamp))
        except WireError as exc:
            state["error"] = str(exc)
        except queue.Full:
            pass

    subs = [
        session.declare_subscriber(keys.cam_topic(camera, "info"), on_info),
        session.declare_subscriber(keys.cam_topic(camera, "color"), on_color),
        session.declare_subscriber(keys.cam_topic(camera, "depth"), on_depth),
    ]
    deadline = time.perf_counter() + timeout
    acc = None
    try:
        while acc is None or acc.n < n:
            left = deadline - time.perf_counter()
            if left <= 0:
                break
            try:
                depth, stamp = state["depth"].get(timeout=min(left, 0.1))
            except queue.Empty:
                continue
            if state["info"] is None or state["rgb"] is None:
                continue
            if acc is None:
                acc = ViewAverager(camera, state["info"], n)
            acc.add(RGBDFrame(camera, stamp / 1e9, state["rgb"], depth))
    finally:
        for s in subs:
            s.undeclare()
    if acc is None or acc.n == 0:
        why = state["error"] or f"no camera_info + colour + depth on {keys.cam_topic(camera, 'depth')} etc."
        raise WireError(f"{camera}: {why} within {timeout:.1f} s")
    return acc.result()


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
) -> dict[str, ViewReply]:
    """Ask every camera for one averaged view of ``n`` frames, all at once; wait up to ``timeout`` s in all.

    Cameras with a liveliness token get the view query; with ``topics``, the others (a bridged ROS 2 driver,
    or a camera that is offline) are averaged here from their topics (:func:`average_topics`), in parallel.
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

    def finish(cam: str, view, error: str | None) -> None:
        with lock:
            out[cam] = ViewReply(cam, view, error, time.perf_counter() - t0)
        if on_reply is not None:
            on_reply(out[cam])

    def from_topics(cam: str) -> None:
        try:
            finish(cam, average_topics(session, keys, cam, n, timeout), None)
        except WireError as exc:
            finish(cam, None, f"{exc} (no view queryable either: camera offline?)")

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
