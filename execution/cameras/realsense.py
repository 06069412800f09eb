"""Intel RealSense cameras through librealsense (pyrealsense2): a :class:`~vbm.common.camera.CameraSource`.

A live device (``serial``; the first one found if None) or a recording (``file``: the rosbag2 ``.db3`` that
librealsense 2.59 records, or a ROS 1 ``.bag``) played through the same pipeline. Colour and depth are
aligned to the colour camera with librealsense's own ``align`` filter, so the intrinsics are the colour
stream's; depth comes as z16 in the device's depth units and is turned into float32 metres (0 invalid).
Frames are stamped with the device timestamp (seconds). A recording loops (``repeat``), paced at its
stream's frame rate (``realtime``) as the device would deliver it. The first ``warmup`` framesets after
start are dropped: their depth is not yet registered to colour (and a device's exposure is settling).

Needs the ``realsense`` extra (``pip install 'vbm-stack[realsense]'``).
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import numpy as np

from vbm.common.camera import CameraError, Intrinsics, RGBDFrame


class RealSenseCamera:
    """See module doc. ``name`` is the camera's id in calib files and keys."""

    def __init__(
        self,
        name: str,
        serial: str | None = None,
        file: str | Path | None = None,
        width: int = 640,
        height: int = 480,
        fps: int = 30,
        timeout_s: float = 5.0,
        realtime: bool = True,
        repeat: bool = True,
        warmup: int = 5,
    ):
        try:
            import pyrealsense2 as rs
        except ImportError:
            raise CameraError(
                f"{name}: the RealSense driver needs pyrealsense2: pip install 'vbm-stack[realsense]'"
            ) from None
        self._rs, self._id, self.timeout_ms = rs, name, int(timeout_s * 1000)
        cfg = rs.config()
        if file is not None:
            file = Path(file)
            if not file.is_file():
                raise CameraError(f"{name}: no RealSense recording at {file}")
            rs.config.enable_device_from_file(cfg, str(file), repeat_playback=repeat)
            cfg.enable_stream(rs.stream.depth)
            cfg.enable_stream(rs.stream.color)
        else:
            if serial:
                cfg.enable_device(str(serial))
            cfg.enable_stream(rs.stream.depth, width, height, rs.format.z16, fps)
            cfg.enable_stream(rs.stream.color, width, height, rs.format.rgb8, fps)
        self.pipe = rs.pipeline()
        try:
            profile = self.pipe.start(cfg)
        except RuntimeError as exc:
            what = f"recording {file}" if file is not None else f"device {serial or '(first found)'}"
            raise CameraError(f"{name}: librealsense cannot open {what}: {exc}") from None
        device = profile.get_device()
        # a recording is played as fast as it is read (librealsense's real-time playback drops framesets
        # when the reader falls behind) and paced here at the stream's rate when ``realtime``
        self.period = 0.0
        if file is not None:
            device.as_playback().set_real_time(False)
            if realtime:
                self.period = 1.0 / max(1, profile.get_stream(rs.stream.color).fps())
        self.depth_scale = float(device.first_depth_sensor().get_depth_scale())
        ci = profile.get_stream(rs.stream.color).as_video_stream_profile().get_intrinsics()
        self._intr = Intrinsics(int(ci.width), int(ci.height), float(ci.fx), float(ci.fy), float(ci.ppx), float(ci.ppy))
        self.align = rs.align(rs.stream.color)
        self.serial = device.get_info(rs.camera_info.serial_number) if file is None else None
        for _ in range(warmup):  # the first framesets after start are not yet registered (nor exposed)
            try:
                self.align.process(self.pipe.wait_for_frames(self.timeout_ms))
            except RuntimeError:
                break

    @property
    def id(self) -> str:
        return self._id

    @property
    def intrinsics(self) -> Intrinsics:
        return self._intr

    def frames(self, n: int) -> Iterator[RGBDFrame]:
        """Up to ``n`` aligned frames; fewer if the device or a non-repeating recording stops delivering."""
        import time

        rs = self._rs
        delivered, last = 0, time.monotonic()
        t_next = last
        while delivered < n:
            if self.period:
                t_next += self.period
                time.sleep(max(0.0, t_next - time.monotonic()))
            if time.monotonic() - last > self.timeout_ms / 1000:
                return  # nothing for a whole timeout: the device stopped or the recording ended
            try:
                fs = self.align.process(self.pipe.wait_for_frames(self.timeout_ms))
            except RuntimeError:  # a looping recording may miss a frameset at its loop point: try again
                continue
            depth, color = fs.get_depth_frame(), fs.get_color_frame()
            if not depth or not color:  # a frameset without both: not a frame
                continue
            delivered += 1
            last = time.monotonic()
            d = np.asanyarray(depth.get_data()).astype(np.float32) * np.float32(self.depth_scale)
            rgb = np.asanyarray(color.get_data())
            if color.get_profile().format() == rs.format.bgr8:
                rgb = rgb[..., ::-1]
            yield RGBDFrame(self._id, color.get_timestamp() / 1000.0, np.ascontiguousarray(rgb, np.uint8), d)

    def close(self) -> None:
        try:
            self.pipe.stop()
        except RuntimeError:
            pass
