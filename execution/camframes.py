"""RGB-D camera frames over zenoh (``<ns>/cams/<camera>/rgbd``), so camera drivers can run in other processes.

Wire format (zenoh encoding ``application/octet-stream``), little-endian::

    b"VBMF" | u32 header length | header (UTF-8 JSON) | rgb bytes (H*W*3 uint8) | depth bytes

header: ``{"v": 1, "camera": "cam0", "stamp_ns": int, "width": W, "height": H, "K": [9 floats, row-major],
"T_world_camera": [16 floats, row-major], "depth_encoding": "32FC1" | "16UC1"}``. ``32FC1`` is float32
metres (0 or NaN = invalid); ``16UC1`` is uint16 millimetres (0 = invalid), as many devices give it;
:func:`decode_frame` always returns float32 metres. Frames are dicts with the keys the recorder takes
(:meth:`logs.recorder.McapRecorder.camera_frame`).
"""

from __future__ import annotations

import json
import queue
import struct
import threading
import time

import numpy as np

from vbm.execution.keys import Keys

MAGIC = b"VBMF"


class FrameError(ValueError):
    """A camera frame message is malformed."""


def encode_frame(
    camera: str, rgb: np.ndarray, depth: np.ndarray, K, T_world_camera, stamp_ns: int | None = None
) -> bytes:
    rgb = np.ascontiguousarray(rgb, dtype=np.uint8)
    depth = np.asarray(depth)
    h, w = depth.shape[:2]
    if rgb.shape != (h, w, 3):
        raise FrameError(f"rgb must be ({h}, {w}, 3) uint8 like the depth image, got {rgb.shape}")
    if depth.dtype == np.uint16:
        enc, dbytes = "16UC1", np.ascontiguousarray(depth, dtype="<u2").tobytes()
    else:
        enc, dbytes = "32FC1", np.ascontiguousarray(depth, dtype="<f4").tobytes()
    header = {
        "v": 1,
        "camera": camera,
        "stamp_ns": int(time.time_ns() if stamp_ns is None else stamp_ns),
        "width": int(w),
        "height": int(h),
        "K": np.asarray(K, dtype=np.float64).reshape(9).tolist(),
        "T_world_camera": np.asarray(T_world_camera, dtype=np.float64).reshape(16).tolist(),
        "depth_encoding": enc,
    }
    hb = json.dumps(header, separators=(",", ":")).encode()
    return MAGIC + struct.pack("<I", len(hb)) + hb + rgb.tobytes() + dbytes


def decode_frame(data: bytes) -> dict:
    """Bytes -> ``{"camera", "stamp_ns", "rgb" (H,W,3 uint8), "depth" (H,W float32 m), "K", "T_world_camera"}``."""
    data = bytes(data)
    if len(data) < 8 or data[:4] != MAGIC:
        raise FrameError("not a camera frame (no VBMF magic)")
    (n,) = struct.unpack("<I", data[4:8])
    try:
        hd = json.loads(data[8 : 8 + n])
        w, h, enc = int(hd["width"]), int(hd["height"]), hd["depth_encoding"]
    except (ValueError, KeyError, TypeError) as exc:
        raise FrameError(f"bad frame header: {exc}") from None
    body = data[8 + n :]
    nb = h * w * 3
    dsize = {"32FC1": 4, "16UC1": 2}.get(enc)
    if dsize is None:
        raise FrameError(f"unknown depth encoding {enc!r}")
    if len(body) != nb + h * w * dsize:
        raise FrameError(f"frame body is {len(body)} bytes, expected {nb + h * w * dsize} for {w}x{h}")
    rgb = np.frombuffer(body[:nb], np.uint8).reshape(h, w, 3).copy()
    if enc == "16UC1":
        depth = np.frombuffer(body[nb:], "<u2").reshape(h, w).astype(np.float32) / 1000.0
    else:
        depth = np.frombuffer(body[nb:], "<f4").reshape(h, w).astype(np.float32)
    return {
        "camera": hd["camera"],
        "stamp_ns": int(hd["stamp_ns"]),
        "rgb": rgb,
        "depth": depth,
        "K": np.asarray(hd["K"], dtype=np.float64).reshape(3, 3),
        "T_world_camera": np.asarray(hd["T_world_camera"], dtype=np.float64).reshape(4, 4),
    }


class CameraPublisher:
    """Publishes one camera's frames on ``<ns>/cams/<camera>/rgbd``."""

    def __init__(self, session, keys: Keys, camera: str):
        import zenoh

        self.camera = camera
        # BLOCK: a burst of frames (the averaging stage wants N of them) must not be dropped on a full queue
        self._pub = session.declare_publisher(
            keys.camera(camera),
            encoding=zenoh.Encoding.APPLICATION_OCTET_STREAM,
            congestion_control=zenoh.CongestionControl.BLOCK,
        )

    def wait_subscribers(self, timeout: float = 2.0) -> bool:
        """True once a subscriber matches this camera's key (frames put before that are not delivered)."""
        deadline = time.perf_counter() + timeout
        while not self._pub.matching_status.matching:
            if time.perf_counter() > deadline:
                return False
            time.sleep(0.005)
        return True

    def publish(self, rgb, depth, K, T_world_camera, stamp_ns: int | None = None) -> None:
        self._pub.put(encode_frame(self.camera, rgb, depth, K, T_world_camera, stamp_ns))

    def close(self) -> None:
        self._pub.undeclare()


class FrameCollector:
    """Subscribes to every camera's frames; :meth:`collect` waits for ``n`` frames of each named camera."""

    def __init__(self, session, keys: Keys, maxsize: int = 1000):
        self.keys = keys
        self._q: queue.Queue = queue.Queue(maxsize)
        self.bad = 0
        self._lock = threading.Lock()
        self._sub = session.declare_subscriber(keys.all_cameras, self._on)

    def _on(self, sample) -> None:
        try:
            f = decode_frame(sample.payload.to_bytes())
        except FrameError:
            with self._lock:
                self.bad += 1
            return
        try:
            self._q.put_nowait(f)
        except queue.Full:
            pass  # the consumer is behind: drop (the averaging stage needs N frames, not every frame)

    def collect(self, cameras: list[str], n: int, timeout: float) -> dict[str, list[dict]]:
        """``{camera: [n frames]}``; raises TimeoutError naming the cameras that fell short."""
        out: dict[str, list[dict]] = {c: [] for c in cameras}
        deadline = time.perf_counter() + timeout
        while any(len(v) < n for v in out.values()):
            left = deadline - time.perf_counter()
            if left <= 0:
                short = {c: len(v) for c, v in out.items() if len(v) < n}
                raise TimeoutError(f"camera frames missing after {timeout:.1f} s: got {short} of {n} each")
            try:
                f = self._q.get(timeout=left)
            except queue.Empty:
                continue
            if f["camera"] in out and len(out[f["camera"]]) < n:
                out[f["camera"]].append(f)
        return out

    def close(self) -> None:
        self._sub.undeclare()
