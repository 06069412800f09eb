"""Intel RealSense cameras through librealsense (pyrealsense2): a :class:`~vbm.common.camera.CameraSource`.

A live device (``serial``; the first one found if None) or a recording (``file``: the rosbag2 ``.db3`` that
librealsense 2.59 records, or a ROS 1 ``.bag``) played through the same pipeline. Colour and depth are
aligned to the colour camera with librealsense's own ``align`` filter, so the intrinsics are the colour
stream's; depth comes as z16 in the device's depth units and is turned into float32 metres (0 invalid).
Frames are stamped with the device timestamp (seconds). A recording loops (``repeat``), paced at its
stream's frame rate (``realtime``) as the device would deliver it. The first ``warmup`` framesets after
start are dropped: their depth is not yet registered to colour (and a device's exposure is settling).

Device controls (a live device only; :mod:`vbm.execution.cameras.realsense_options`): ``options`` sets the
visual preset, the emitter, the laser power and the exposure on the stereo module once the pipeline runs
(``vbm-camera realsense --option visual_preset="High Accuracy"``); ``RealSenseCamera.list_devices()`` lists the
attached devices (``vbm-camera realsense --list``).

Needs the ``realsense`` extra (``pip install 'vbm-stack[realsense]'``).
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping
from pathlib import Path

import numpy as np

from vbm.common.camera import CameraError, Intrinsics, RGBDFrame, plumb_bob_from_modified_brown_conrady
from vbm.execution.cameras import realsense_options
from vbm.execution.cameras.controls import short
from vbm.execution.cameras.realsense_options import RealSenseOptions, apply_options


def _enum_name(v) -> str:
    """``rs.distortion.inverse_brown_conrady`` (a pybind11 enum, or its name as a string) -> its lower-case name."""
    name = getattr(v, "name", None) or str(v)
    return str(name).rsplit(".", 1)[-1].lower()


def intrinsics_from_rs(ci, camera_id: str = "camera") -> Intrinsics:
    """librealsense's ``rs.intrinsics`` of the colour stream -> :class:`Intrinsics`, its distortion as ROS models it.

    Args:
        ci: ``width``, ``height``, ``fx``, ``fy``, ``ppx``, ``ppy`` (pixels), ``model`` (``rs.distortion``) and
            ``coeffs`` (5 floats), as ``video_stream_profile.get_intrinsics()`` gives them.
        camera_id: named in the errors.

    The models, as realsense2_camera publishes them in CameraInfo (coefficients in OpenCV's order):

    * ``none``: no distortion; ``brown_conrady``: ``plumb_bob`` (k1, k2, p1, p2, k3) as they are;
    * ``modified_brown_conrady``, ``inverse_brown_conrady`` (the D400 colour streams): librealsense projects both
      with the tangential terms on the radially distorted point: ``plumb_bob`` with the same coefficients where
      the tangential ones are 0, else fitted to that model
      (:func:`~vbm.common.camera.plumb_bob_from_modified_brown_conrady`; hundredths of a pixel off);
    * ``kannala_brandt4`` (the fisheye streams): ``equidistant`` (k1, k2, k3, k4).

    Raises:
        CameraError: unreadable intrinsics, bad coefficients, or ``ftheta`` (no ROS model); one line naming the
            camera.
    """
    try:
        w, h = int(ci.width), int(ci.height)
        fx, fy, cx, cy = float(ci.fx), float(ci.fy), float(ci.ppx), float(ci.ppy)
        model = _enum_name(getattr(ci, "model", "none"))
        coeffs = [float(c) for c in (getattr(ci, "coeffs", None) or ())]
    except (AttributeError, TypeError, ValueError) as exc:
        raise CameraError(f"camera {camera_id}: colour intrinsics are unreadable: {exc}") from None
    coeffs = (coeffs + [0.0] * 5)[:5]
    if model == "none" or not any(coeffs):
        ros, d = "plumb_bob", ()
    elif model == "brown_conrady":
        ros, d = "plumb_bob", tuple(coeffs)
    elif model in ("modified_brown_conrady", "inverse_brown_conrady"):
        ros, d = "plumb_bob", plumb_bob_from_modified_brown_conrady(coeffs, w, h, fx, fy, cx, cy)[0]
    elif model == "kannala_brandt4":
        ros, d = "equidistant", tuple(coeffs[:4])
    else:
        raise CameraError(f"camera {camera_id}: RealSense distortion model {model!r} has no ROS counterpart")
    try:
        return Intrinsics(w, h, fx, fy, cx, cy, ros, d)
    except CameraError as exc:
        raise CameraError(f"camera {camera_id}: {exc}") from None


class RealSenseCamera:
    """See module doc. ``name`` is the camera's id in calib files and keys. ``options``: device controls
    (:class:`~vbm.execution.cameras.realsense_options.RealSenseOptions`, or its ``{name: value}`` pairs: visual
    preset, emitter, laser power, exposure), set on the device's stereo module once the pipeline runs, before the
    warm-up; a live device only. ``applied_options``: what was set, ``name=value``."""

    options_model = RealSenseOptions  # vbm-camera checks --option NAME=VALUE with it before opening the device
    list_devices = staticmethod(realsense_options.list_devices)  # vbm-camera realsense --list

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
        options: RealSenseOptions | Mapping[str, object] | None = None,
    ):
        options = RealSenseOptions.coerce(options)
        if file is not None and options.given():
            raise CameraError(f"{name}: device options ({options.describe()}) need a live device, not a recording")
        self.applied_options: list[str] = []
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
        if options.given():
            self._apply_options(rs, device, options, serial)
        # a recording is played as fast as it is read (librealsense's real-time playback drops framesets
        # when the reader falls behind) and paced here at the stream's rate when ``realtime``
        self.period = 0.0
        if file is not None:
            device.as_playback().set_real_time(False)
            if realtime:
                self.period = 1.0 / max(1, profile.get_stream(rs.stream.color).fps())
        self.depth_scale = float(device.first_depth_sensor().get_depth_scale())
        ci = profile.get_stream(rs.stream.color).as_video_stream_profile().get_intrinsics()
        self._intr = intrinsics_from_rs(ci, name)
        self.align = rs.align(rs.stream.color)
        self.serial = device.get_info(rs.camera_info.serial_number) if file is None else None
        for _ in range(warmup):  # the first framesets after start are not yet registered (nor exposed)
            try:
                self.align.process(self.pipe.wait_for_frames(self.timeout_ms))
            except RuntimeError:
                break

    def _apply_options(self, rs, device, options: RealSenseOptions, serial: str | None) -> None:
        """Set ``options`` on the device's stereo module; on failure the pipeline is stopped and the one-line
        CameraError raised."""
        try:
            found = device.get_info(rs.camera_info.serial_number)
        except RuntimeError:
            found = serial or "(first found)"
        try:
            self.applied_options = apply_options(
                rs, device.first_depth_sensor(), options, f"{self._id}: RealSense {found}"
            )
        except (CameraError, RuntimeError) as exc:
            self.close()
            if isinstance(exc, CameraError):
                raise
            raise CameraError(
                f"{self._id}: RealSense {found} has no stereo module for the options: {short(exc)}"
            ) from None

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
