"""Orbbec cameras through the Orbbec SDK v2 (pyorbbecsdk): a :class:`~vbm.common.camera.CameraSource`.

The twin of :mod:`vbm.execution.cameras.realsense`. A live device (``serial``; the first one found if None) or a
recording (``file``: the ``.bag`` that the SDK's ``RecordDevice`` writes) played through the SDK's own
``PlaybackDevice`` and the same ``Pipeline``. Depth is aligned to the colour camera with the SDK's own
``AlignFilter(align_to_stream=COLOR_STREAM)``, so the intrinsics are the colour stream's (its profile's
``get_intrinsic()``, else the pipeline's ``get_camera_param().rgb_intrinsic``). Depth comes as 16-bit values
in the frame's depth scale (``DepthFrame.get_depth_scale()``: millimetres per unit) and is turned into
float32 metres (0 invalid); colour comes in whatever format the device delivers (RGB, BGR, RGBA, BGRA,
YUYV/YUY2, UYVY, NV12, NV21, I420, MJPG) and is turned into rgb8 (OpenCV, imported when first needed).
Frames are stamped with the colour frame's device timestamp (seconds). The first ``warmup`` framesets after
start are dropped (the device's exposure and the depth/colour sync are settling).

A recording is paced by the SDK itself at its recorded timing, as the device delivered it; the SDK has no
"as fast as read" mode, so ``realtime`` is accepted for the signature shared with the RealSense driver but
a recording always plays in real time, and framesets a reader does not take in time are dropped (as from a
device). A recording loops when ``repeat`` (the pipeline is restarted when the SDK reports the end).

The pure conversion functions (:func:`color_to_rgb`, :func:`depth_to_metres`, :func:`intrinsics_from_param`,
:func:`frame_from_frameset`, :func:`align_frameset`) need neither the SDK nor a device: they take the
SDK's data layouts and format *names* (``OBFormat.name``) and work on any object with the SDK's frame
interface.

Device controls (a live device only; :mod:`vbm.execution.cameras.orbbec_options`): ``options`` sets the depth
work mode, a depth preset, the laser, LDP, the laser power and the depth exposure before the streams start
(``vbm-camera orbbec --option laser=off``); ``OrbbecCamera.list_devices()`` lists the attached devices
(``vbm-camera orbbec --list``).

Needs ``pip install --no-deps pyorbbecsdk2==2.1.2``. ``--no-deps`` because that wheel's metadata pins
``open3d==0.18.0`` and ``numpy<2`` (on Python < 3.12; plus opencv-python, pygame, pynput, av), which only its
bundled examples need: the binding itself runs on numpy 2, and installing its dependencies would downgrade
this project's numpy 2 and open3d 0.20 (and put opencv-python beside opencv-python-headless).
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping
from pathlib import Path

import numpy as np

from vbm.common.camera import CameraError, Intrinsics, RGBDFrame, plumb_bob_from_modified_brown_conrady
from vbm.execution.cameras import orbbec_options
from vbm.execution.cameras.orbbec_options import OrbbecOptions, apply_options

# colour formats (the SDK's OBFormat names) that color_to_rgb reads, in the order a live device is asked for
COLOR_FORMATS = ("RGB", "BGR", "YUYV", "YUY2", "UYVY", "NV12", "NV21", "I420", "MJPG", "RGBA", "BGRA")
# depth formats: 16-bit little-endian values in the frame's depth scale
DEPTH_FORMATS = ("Y16", "Z16")

_PACKED_BYTES = {"RGB": 3, "BGR": 3, "RGBA": 4, "BGRA": 4, "YUYV": 2, "YUY2": 2, "UYVY": 2}
_PLANAR_420 = ("NV12", "NV21", "I420")
_ENDED = object()  # _next(): a non-repeating recording is over


def _one_line(exc: BaseException) -> str:
    text = str(exc).strip()
    return text.splitlines()[0] if text else exc.__class__.__name__


def format_name(fmt) -> str:
    """The SDK's name of a frame format: ``OBFormat.RGB`` -> ``"RGB"`` (any enum with ``.name``; a str is
    upper-cased), so the conversions below never need the SDK's enums."""
    if isinstance(fmt, str):
        return fmt.upper()
    name = getattr(fmt, "name", None)
    return name if isinstance(name, str) else str(fmt).rsplit(".", 1)[-1]


def _buffer(data) -> np.ndarray:
    """A frame payload (``get_data()``'s 1-D uint8 array, bytes, any buffer or array) -> 1-D uint8 view."""
    if isinstance(data, np.ndarray):
        return np.ascontiguousarray(data).reshape(-1).view(np.uint8)
    return np.frombuffer(memoryview(data), np.uint8)


def color_to_rgb(data, fmt_name: str, width: int, height: int, camera_id: str = "camera") -> np.ndarray:
    """One colour frame's payload, as the SDK delivers it, -> RGB.

    Args:
        data: the frame's bytes: ``get_data()``'s flat uint8 array (or bytes, any buffer; an (H, W, C)
            uint8 array is read as its bytes), packed rows without padding for the raw formats.
        fmt_name: the SDK's format name (``OBFormat.name``): RGB, BGR, RGBA, BGRA (3 / 4 bytes a pixel),
            YUYV = YUY2 (Y0 U Y1 V), UYVY (U Y0 V Y1), NV12 / NV21 (Y plane, then interleaved UV / VU at
            half resolution), I420 (Y, U, V planes), MJPG (one JPEG image, any size in bytes).
        width, height: the frame size in pixels (``get_width()``, ``get_height()``).
        camera_id: named in the errors.
    Returns:
        (height, width, 3) uint8 RGB, a new C-contiguous array (never a view of the SDK's buffer).
    Raises:
        CameraError: a format not listed, a payload whose size does not fit the format and size, a JPEG that
            does not decode or decodes to another size (one line, naming the camera).
    """
    fmt, w, h = format_name(fmt_name), int(width), int(height)
    if w <= 0 or h <= 0:
        raise CameraError(f"camera {camera_id}: colour frame size must be positive, got {w} x {h}")
    buf = _buffer(data)
    if fmt == "MJPG":
        import cv2

        bgr = cv2.imdecode(buf, cv2.IMREAD_COLOR) if buf.size else None
        if bgr is None:
            raise CameraError(f"camera {camera_id}: MJPG colour frame ({buf.size} bytes) does not decode as a JPEG")
        if bgr.shape[:2] != (h, w):
            raise CameraError(
                f"camera {camera_id}: MJPG colour frame decodes to {bgr.shape[1]} x {bgr.shape[0]} but the frame "
                f"says {w} x {h}"
            )
        return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
    if fmt in _PACKED_BYTES:
        need = w * h * _PACKED_BYTES[fmt]
    elif fmt in _PLANAR_420:
        if w % 2 or h % 2:
            raise CameraError(f"camera {camera_id}: {fmt} colour frame needs an even size, got {w} x {h}")
        need = w * h * 3 // 2
    else:
        raise CameraError(
            f"camera {camera_id}: colour format {fmt} is not supported (supported: {', '.join(COLOR_FORMATS)})"
        )
    if buf.size != need:
        raise CameraError(f"camera {camera_id}: {fmt} colour frame of {w} x {h} needs {need} bytes, got {buf.size}")
    if fmt in ("RGB", "BGR", "RGBA", "BGRA"):
        px = buf.reshape(h, w, _PACKED_BYTES[fmt])
        order = [0, 1, 2] if fmt.startswith("RGB") else [2, 1, 0]
        return np.ascontiguousarray(px[..., order])  # fancy indexing: a copy
    import cv2

    if fmt in ("YUYV", "YUY2", "UYVY"):
        code = cv2.COLOR_YUV2RGB_UYVY if fmt == "UYVY" else cv2.COLOR_YUV2RGB_YUY2
        return cv2.cvtColor(buf.reshape(h, w, 2), code)
    code = {"NV12": cv2.COLOR_YUV2RGB_NV12, "NV21": cv2.COLOR_YUV2RGB_NV21, "I420": cv2.COLOR_YUV2RGB_I420}[fmt]
    return cv2.cvtColor(buf.reshape(h * 3 // 2, w), code)


def depth_to_metres(
    data, scale: float, width: int | None = None, height: int | None = None, camera_id: str = "camera"
) -> np.ndarray:
    """One depth frame's payload -> metres.

    Args:
        data: 16-bit depth values: a uint16 (H, W) array, or the frame's bytes as ``get_data()`` gives them
            (flat uint8 array, bytes or any buffer: little-endian uint16, row-major, no padding).
        scale: the frame's depth scale (``DepthFrame.get_depth_scale()``): millimetres per unit, so
            metres = value * scale / 1000 (1.0: millimetres; 0.1: tenths of a millimetre).
        width, height: the frame size in pixels; needed for a flat payload, checked against an (H, W) array.
        camera_id: named in the errors.
    Returns:
        (height, width) float32 metres along the optical axis, 0 where the value is 0 (no depth); computed in
        float64 and rounded once to float32.
    Raises:
        CameraError: a payload whose size does not fit the frame size, a scale that is not a positive number.
    """
    try:
        s = float(scale)
    except (TypeError, ValueError):
        s = float("nan")
    if not (np.isfinite(s) and s > 0):
        raise CameraError(f"camera {camera_id}: depth scale must be a positive number of mm per unit, got {scale!r}")
    if isinstance(data, np.ndarray) and data.ndim == 2 and data.dtype == np.uint16:
        if width is not None and height is not None and data.shape != (int(height), int(width)):
            raise CameraError(
                f"camera {camera_id}: depth image is {data.shape[1]} x {data.shape[0]} but the frame says "
                f"{int(width)} x {int(height)}"
            )
        values = data
    else:
        if width is None or height is None:
            raise CameraError(f"camera {camera_id}: a flat depth payload needs the frame's width and height")
        w, h = int(width), int(height)
        buf = _buffer(data)
        if w <= 0 or h <= 0 or buf.size != 2 * w * h:
            raise CameraError(
                f"camera {camera_id}: 16-bit depth frame of {w} x {h} needs {2 * w * h} bytes, got {buf.size}"
            )
        values = buf.view("<u2").reshape(h, w)
    return (values.astype(np.float64) * (s / 1000.0)).astype(np.float32)


def _model_name(model) -> str:
    """``OBCameraDistortionModel.BROWN_CONRADY_K6`` (an enum, or a name) -> ``brown_conrady_k6``."""
    name = str(getattr(model, "name", None) or model).rsplit(".", 1)[-1].lower()
    return name.removeprefix("ob_distortion_")


def distortion_from_ob(dist, width: int, height: int, fx: float, fy: float, cx: float, cy: float, camera_id="camera"):
    """The SDK's ``OBCameraDistortion`` (``k1`` .. ``k6``, ``p1``, ``p2``; ``model`` where the SDK has it) -> the
    ROS distortion model and its coefficients (OpenCV's order), as orbbec_camera publishes them in CameraInfo.

    * ``brown_conrady``: ``plumb_bob`` (k1, k2, p1, p2, k3); ``brown_conrady_k6``: ``rational_polynomial``
      (k1, k2, p1, p2, k3, k4, k5, k6); ``kannala_brandt4``: ``equidistant`` (k1, k2, k3, k4); ``none``: none;
    * ``modified_brown_conrady`` / ``inverse_brown_conrady`` (librealsense's models, tangential terms on the radially
      distorted point): ``plumb_bob``, fitted (:func:`~vbm.common.camera.plumb_bob_from_modified_brown_conrady`);
    * no ``model`` (pyorbbecsdk before 2.x): ``rational_polynomial`` when k4 .. k6 are used, else ``plumb_bob``.

    Args:
        width, height, fx, fy, cx, cy: the colour image's size and K (pixels; for the fit).
    Returns:
        (distortion_model, d tuple of floats; empty: none).
    Raises:
        CameraError: unreadable coefficients or an unknown model (one line naming the camera).
    """
    try:
        k1, k2, k3, k4, k5, k6, p1, p2 = (float(getattr(dist, k, 0.0) or 0.0) for k in _OB_COEFFS)
    except (TypeError, ValueError) as exc:
        raise CameraError(f"camera {camera_id}: colour distortion is unreadable: {_one_line(exc)}") from None
    model = _model_name(dist.model) if getattr(dist, "model", None) is not None else None
    if model is None:
        model = "brown_conrady_k6" if (k4, k5, k6) != (0.0, 0.0, 0.0) else "brown_conrady"
    if model == "none" or not any((k1, k2, k3, k4, k5, k6, p1, p2)):
        return "plumb_bob", ()
    if model == "brown_conrady":
        return "plumb_bob", (k1, k2, p1, p2, k3)
    if model == "brown_conrady_k6":
        return "rational_polynomial", (k1, k2, p1, p2, k3, k4, k5, k6)
    if model == "kannala_brandt4":
        return "equidistant", (k1, k2, k3, k4)
    if model in ("modified_brown_conrady", "inverse_brown_conrady"):
        d, _ = plumb_bob_from_modified_brown_conrady((k1, k2, p1, p2, k3), width, height, fx, fy, cx, cy)
        return "plumb_bob", d
    raise CameraError(f"camera {camera_id}: Orbbec distortion model {model!r} has no ROS counterpart")


_OB_COEFFS = ("k1", "k2", "k3", "k4", "k5", "k6", "p1", "p2")


def intrinsics_from_param(
    param, width: int | None = None, height: int | None = None, camera_id: str = "camera", distortion=None
) -> Intrinsics:
    """The SDK's colour intrinsics -> :class:`Intrinsics`, the lens distortion included.

    Args:
        param: an ``OBCameraIntrinsic`` (``fx``, ``fy``, ``cx``, ``cy`` in pixels, OpenCV convention;
            ``width``, ``height``), as ``VideoStreamProfile.get_intrinsic()`` gives it, or an
            ``OBCameraParam`` (``Pipeline.get_camera_param()``), whose ``rgb_intrinsic`` is taken (and its
            ``rgb_distortion``, unless ``distortion`` is given).
        width, height: the colour stream's image size. When the intrinsics are for another size they are
            scaled to it (pixel-centre convention kept; the distortion, on normalised coordinates, is unchanged);
            when they report no size (0) this size is theirs.
        camera_id: named in the errors.
        distortion: an ``OBCameraDistortion`` (``VideoStreamProfile.get_distortion()``), see
            :func:`distortion_from_ob`; None: the param's ``rgb_distortion``, else none.
    Raises:
        CameraError: no size at all, non-positive focal lengths (the device reported no calibration), or a
            distortion it cannot take.
    """
    if distortion is None:
        distortion = getattr(param, "rgb_distortion", None)
    intr = getattr(param, "rgb_intrinsic", param)
    try:
        fx, fy, cx, cy = (float(getattr(intr, k)) for k in ("fx", "fy", "cx", "cy"))
        iw, ih = int(getattr(intr, "width", 0) or 0), int(getattr(intr, "height", 0) or 0)
    except (AttributeError, TypeError, ValueError) as exc:
        raise CameraError(f"camera {camera_id}: colour intrinsics are unreadable: {_one_line(exc)}") from None
    w, h = int(width or iw), int(height or ih)
    if w <= 0 or h <= 0:
        raise CameraError(f"camera {camera_id}: colour intrinsics have no image size ({iw} x {ih})")
    if not (fx > 0 and fy > 0 and np.isfinite([fx, fy, cx, cy]).all()):
        raise CameraError(
            f"camera {camera_id}: colour intrinsics are not a calibration (fx={fx} fy={fy} cx={cx} cy={cy})"
        )
    if iw > 0 and ih > 0 and (iw, ih) != (w, h):  # calibrated at another resolution: scale to the stream's
        sx, sy = w / iw, h / ih
        fx, fy, cx, cy = fx * sx, fy * sy, (cx + 0.5) * sx - 0.5, (cy + 0.5) * sy - 0.5
    model, d = ("plumb_bob", ())
    if distortion is not None:
        model, d = distortion_from_ob(distortion, w, h, fx, fy, cx, cy, camera_id)
    try:
        return Intrinsics(w, h, fx, fy, cx, cy, model, d)
    except CameraError as exc:
        raise CameraError(f"camera {camera_id}: colour {exc}") from None


def frame_stamp(frame) -> float:
    """The frame's device timestamp in seconds (``get_timestamp_us()``; ``get_timestamp()`` ms where a frame
    has no microsecond one). Not the host clock (``get_system_timestamp_us()``)."""
    us = getattr(frame, "get_timestamp_us", None)
    if us is not None:
        return int(us()) / 1e6
    return int(frame.get_timestamp()) / 1e3


def align_frameset(frameset, align, camera_id: str = "camera", sdk_errors: tuple = (RuntimeError,)):
    """Depth aligned to colour by the SDK's ``AlignFilter(align_to_stream=COLOR_STREAM)``.

    Args:
        frameset: a frameset with colour and depth (``Pipeline.wait_for_frames()``).
        align: the filter (anything with ``process(frameset)``).
        sdk_errors: the exceptions the SDK raises (``RuntimeError``, ``pyorbbecsdk.OBError``).
    Returns:
        the aligned frameset (a result that comes back as a plain frame is cast with ``as_frame_set()``), or
        None when the filter produced nothing for this frameset.
    Raises:
        CameraError: the filter failed (e.g. the streams carry no calibration), one line naming the camera.
    """
    try:
        out = align.process(frameset)
        if out is not None and not hasattr(out, "get_color_frame"):
            out = out.as_frame_set()
    except sdk_errors as exc:
        raise CameraError(
            f"camera {camera_id}: the SDK's depth-to-colour AlignFilter failed: {_one_line(exc)}"
        ) from None
    return out


def frame_from_frameset(frameset, camera_id: str, intrinsics: Intrinsics | None = None) -> RGBDFrame:
    """An aligned frameset (depth already registered to colour) -> :class:`RGBDFrame`.

    Works on any object with the SDK's interface: ``get_color_frame()`` / ``get_depth_frame()`` (None when
    absent); frames with ``get_width()``, ``get_height()``, ``get_format()`` (an ``OBFormat`` or its name),
    ``get_data()`` (the payload's flat uint8 array), ``get_timestamp_us()``; the depth frame with
    ``get_depth_scale()`` (mm per unit).

    Returns:
        rgb (H, W, 3) uint8, depth (H, W) float32 metres (0 invalid), stamp the colour frame's device time (s).
    Raises:
        CameraError: a missing frame, an unsupported format, a payload that does not fit, depth not the colour
            image's size (not aligned), or a size other than ``intrinsics``' (one line, naming the camera).
    """
    color = frameset.get_color_frame()
    depth = frameset.get_depth_frame()
    if color is None:
        raise CameraError(f"camera {camera_id}: the frameset has no colour frame")
    if depth is None:
        raise CameraError(f"camera {camera_id}: the frameset has no depth frame")
    w, h = int(color.get_width()), int(color.get_height())
    rgb = color_to_rgb(color.get_data(), format_name(color.get_format()), w, h, camera_id)
    dfmt = format_name(depth.get_format())
    if dfmt not in DEPTH_FORMATS:
        raise CameraError(f"camera {camera_id}: depth format {dfmt} is not 16-bit depth ({', '.join(DEPTH_FORMATS)})")
    dw, dh = int(depth.get_width()), int(depth.get_height())
    if (dw, dh) != (w, h):
        raise CameraError(
            f"camera {camera_id}: depth is {dw} x {dh} but colour is {w} x {h}: depth is not aligned to colour"
        )
    d = depth_to_metres(depth.get_data(), depth.get_depth_scale(), dw, dh, camera_id)
    if intrinsics is not None and intrinsics.shape != (h, w):
        raise CameraError(
            f"camera {camera_id}: frame is {w} x {h} but the intrinsics say {intrinsics.width} x {intrinsics.height}"
        )
    return RGBDFrame(camera_id, frame_stamp(color), rgb, d)


class OrbbecCamera:
    """See module doc. ``name`` is the camera's id in calib files and keys. ``options``: device controls
    (:class:`~vbm.execution.cameras.orbbec_options.OrbbecOptions`, or its ``{name: value}`` pairs: depth work
    mode, preset, laser, LDP, laser power, exposure), set on the device before its streams start; a live device
    only. ``applied_options``: what was set, ``name=value``."""

    options_model = OrbbecOptions  # vbm-camera checks --option NAME=VALUE with it before opening the device
    list_devices = staticmethod(orbbec_options.list_devices)  # vbm-camera orbbec --list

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
        options: OrbbecOptions | Mapping[str, object] | None = None,
    ):
        self._options = OrbbecOptions.coerce(options)
        if file is not None and self._options.given():
            raise CameraError(
                f"{name}: device options ({self._options.describe()}) need a live device, not a recording"
            )
        self.applied_options: list[str] = []
        try:
            import pyorbbecsdk as ob
        except ImportError:
            raise CameraError(
                f"{name}: the Orbbec driver needs pyorbbecsdk: pip install --no-deps pyorbbecsdk2==2.1.2"
            ) from None

        self._ob, self._id, self.timeout_ms = ob, name, int(timeout_s * 1000)
        self._errors = (RuntimeError, ob.OBError)
        self._wait_ms = max(1, min(self.timeout_ms, 100))  # short waits: a finished recording is noticed soon
        self.realtime, self.repeat = realtime, repeat  # realtime: the SDK always plays a recording in real time
        self._playback = self._ctx = self.serial = None
        self._started = False
        if file is not None:
            what, color_profile, depth_profile = self._open_recording(Path(file))
        else:
            what, color_profile, depth_profile = self._open_live(serial, width, height, fps)
        self.color_format = self._check_formats(color_profile, depth_profile, what)
        self._start(color_profile, depth_profile, what)
        self._start_align(color_profile)
        self._warm_up(warmup, timeout_s)

    # ------------------------------------------------------------------------------ setup
    def _open_recording(self, file: Path):
        """Open the SDK recording ``file`` in a pipeline: (what, colour profile, depth profile) as recorded."""
        ob = self._ob
        if not file.is_file():
            raise CameraError(f"{self._id}: no Orbbec SDK recording at {file}")
        what = f"recording {file}"
        try:
            self._playback = ob.PlaybackDevice(str(file))
            self.pipe = ob.Pipeline(self._playback)
        except self._errors as exc:
            raise CameraError(f"{self._id}: the Orbbec SDK cannot open {what}: {_one_line(exc)}") from None
        color_profile = self._recorded_profile(ob.OBSensorType.COLOR_SENSOR, "colour", what)
        depth_profile = self._recorded_profile(ob.OBSensorType.DEPTH_SENSOR, "depth", what)
        return what, color_profile, depth_profile

    def _open_live(self, serial: str | None, width: int, height: int, fps: int):
        """Open a live device in a pipeline: (what, colour profile, depth profile) at ``width`` x ``height`` px
        and ``fps`` (colour in a format this driver reads, depth Y16)."""
        ob = self._ob
        device = self._open_device(serial)
        if self._options.given():  # before the streams start: a work mode or preset switch restarts them
            self.applied_options = apply_options(ob, device, self._options, f"{self._id}: Orbbec {self.serial}")
        what = f"device {self.serial}"
        try:
            self.pipe = ob.Pipeline(device)
        except self._errors as exc:
            raise CameraError(f"{self._id}: the Orbbec SDK cannot open {what}: {_one_line(exc)}") from None
        F = ob.OBFormat
        color_profile = self._pick_profile(
            ob.OBSensorType.COLOR_SENSOR,
            "colour",
            what,
            [(width, height, getattr(F, f), fps) for f in COLOR_FORMATS if hasattr(F, f)],
            f"{width} x {height} @ {fps} fps in a format this driver reads ({', '.join(COLOR_FORMATS)})",
        )
        depth_profile = self._pick_profile(
            ob.OBSensorType.DEPTH_SENSOR,
            "depth",
            what,
            [(width, height, F.Y16, fps), (0, 0, F.Y16, fps)],
            f"Y16 @ {fps} fps",
        )
        return what, color_profile, depth_profile

    def _check_formats(self, color_profile, depth_profile, what: str) -> str:
        """The colour stream's format name, after checking that this driver reads both streams' formats."""
        cfmt, dfmt = format_name(color_profile.get_format()), format_name(depth_profile.get_format())
        if cfmt not in COLOR_FORMATS:
            raise CameraError(f"{self._id}: the colour stream of {what} is {cfmt}, which this driver does not read")
        if dfmt not in DEPTH_FORMATS:
            raise CameraError(f"{self._id}: the depth stream of {what} is {dfmt}, not 16-bit depth (Y16)")
        return cfmt

    def _start(self, color_profile, depth_profile, what: str) -> None:
        """Start the pipeline on both streams (full framesets only; frame sync on a live device if it can)."""
        ob = self._ob
        self._config = ob.Config()
        self._config.enable_stream(color_profile)
        self._config.enable_stream(depth_profile)
        try:  # framesets with both colour and depth only
            self._config.set_frame_aggregate_output_mode(ob.OBFrameAggregateOutputMode.FULL_FRAME_REQUIRE)
        except self._errors:
            pass
        if self._playback is None:
            try:  # colour and depth exposed together (not every device supports it)
                self.pipe.enable_frame_sync()
            except self._errors:
                pass
        try:
            self.pipe.start(self._config)
        except self._errors as exc:
            raise CameraError(f"{self._id}: the Orbbec SDK cannot start {what}: {_one_line(exc)}") from None
        self._started = True

    def _start_align(self, color_profile) -> None:
        """The colour intrinsics and the filter that aligns depth to colour (the pipeline closed if either fails)."""
        ob = self._ob
        try:
            self._intr = self._color_intrinsics(color_profile)
            self.align = ob.AlignFilter(align_to_stream=ob.OBStreamType.COLOR_STREAM)
        except (CameraError, *self._errors) as exc:
            self.close()
            if isinstance(exc, CameraError):
                raise
            raise CameraError(f"{self._id}: the Orbbec SDK cannot align depth to colour: {_one_line(exc)}") from None

    def _warm_up(self, warmup: int, timeout_s: float) -> None:
        """Drop the first ``warmup`` framesets (at most ``timeout_s`` s): exposure and sync settle."""
        import time

        deadline, dropped = time.monotonic() + timeout_s, 0
        while dropped < warmup and time.monotonic() < deadline:  # the first framesets: exposure and sync settle
            try:
                fs = self._next()
            except CameraError:
                break
            if fs is _ENDED:
                break
            if fs is not None:
                dropped += 1
                try:
                    self.align.process(fs)
                except self._errors:
                    pass

    def _open_device(self, serial: str | None):
        ob = self._ob
        self._ctx = ob.Context()
        devices = self._ctx.query_devices()
        count = devices.get_count()
        if count == 0:
            wanted = f" (looking for serial {serial})" if serial else ""
            raise CameraError(
                f"{self._id}: no Orbbec device found{wanted}: is one connected, and are the SDK's udev rules installed?"
            )
        try:
            device = devices.get_device_by_serial_number(str(serial)) if serial else devices.get_device_by_index(0)
        except self._errors as exc:
            found = ", ".join(devices.get_device_serial_number_by_index(i) for i in range(count))
            raise CameraError(
                f"{self._id}: no Orbbec device with serial {serial} (found: {found}): {_one_line(exc)}"
            ) from None
        try:
            self.serial = device.get_device_info().get_serial_number()
        except self._errors:
            self.serial = str(serial) if serial else "(first found)"
        return device

    def _profiles(self, sensor, label: str, what: str):
        try:
            return self.pipe.get_stream_profile_list(sensor)
        except self._errors as exc:
            raise CameraError(f"{self._id}: {what} has no {label} stream: {_one_line(exc)}") from None

    def _pick_profile(self, sensor, label: str, what: str, candidates, wanted: str):
        profiles = self._profiles(sensor, label, what)
        for w, h, fmt, fps in candidates:
            try:
                return profiles.get_video_stream_profile(w, h, fmt, fps)
            except self._errors:
                continue
        raise CameraError(f"{self._id}: {what} offers no {label} stream at {wanted}")

    def _recorded_profile(self, sensor, label: str, what: str):
        profiles = self._profiles(sensor, label, what)
        try:
            return profiles.get_default_video_stream_profile()
        except self._errors as exc:
            raise CameraError(f"{self._id}: {what} has no {label} stream: {_one_line(exc)}") from None

    def _color_intrinsics(self, profile) -> Intrinsics:
        vp = profile.as_video_stream_profile() if hasattr(profile, "as_video_stream_profile") else profile
        w, h = int(vp.get_width()), int(vp.get_height())
        try:
            dist = vp.get_distortion() if hasattr(vp, "get_distortion") else None
            return intrinsics_from_param(vp.get_intrinsic(), w, h, self._id, dist)
        except (CameraError, *self._errors):  # the profile carries none: the pipeline's calibration
            try:
                param = self.pipe.get_camera_param()
            except self._errors as exc:
                raise CameraError(
                    f"{self._id}: the Orbbec SDK reports no colour intrinsics: {_one_line(exc)}"
                ) from None
            return intrinsics_from_param(param, w, h, self._id)

    # ------------------------------------------------------------------------------ frames
    def _recording_over(self) -> bool:
        try:
            return self._playback.get_playback_status() == self._ob.OBPlaybackStatus.STOPPED
        except self._errors:
            return False

    def _next(self):
        """One wait (at most ``_wait_ms``): a frameset or None; a finished recording is restarted when
        ``repeat``, else ``_ENDED``. Raises CameraError when the SDK fails."""
        try:
            fs = self.pipe.wait_for_frames(self._wait_ms)
        except self._errors as exc:
            raise CameraError(
                f"camera {self._id}: the Orbbec SDK failed waiting for frames: {_one_line(exc)}"
            ) from None
        if fs is None and self._playback is not None and self._recording_over():
            if not self.repeat:
                return _ENDED
            try:  # the SDK rewinds a recording when its pipeline stops; starting it plays it again
                self.pipe.stop()
                self.pipe.start(self._config)
            except self._errors as exc:
                raise CameraError(
                    f"camera {self._id}: the Orbbec SDK cannot replay the recording: {_one_line(exc)}"
                ) from None
        return fs

    @property
    def id(self) -> str:
        return self._id

    @property
    def intrinsics(self) -> Intrinsics:
        return self._intr

    def frames(self, n: int) -> Iterator[RGBDFrame]:
        """Up to ``n`` aligned frames; fewer if the device or a non-repeating recording stops delivering.

        A frameset that cannot be used (incomplete, not aligned, a corrupt JPEG) is skipped; when framesets
        keep coming for a whole timeout and none is usable, the last problem is raised as a CameraError."""
        import time

        delivered, last, problem = 0, time.monotonic(), None
        while delivered < n:
            if time.monotonic() - last > self.timeout_ms / 1000:
                if problem is not None:
                    raise CameraError(f"{problem} (no usable frame for {self.timeout_ms / 1000:g} s)")
                return  # nothing for a whole timeout: the device stopped or the recording ended
            try:
                fs = self._next()
                if fs is _ENDED:
                    return
                if fs is None:
                    continue
                aligned = align_frameset(fs, self.align, self._id, self._errors)
                if aligned is None:
                    continue
                frame = frame_from_frameset(aligned, self._id, self._intr)
            except CameraError as exc:
                problem = exc
                continue
            delivered += 1
            last, problem = time.monotonic(), None
            yield frame

    def close(self) -> None:
        if self._started:
            self._started = False
            try:
                self.pipe.stop()
            except self._errors:
                pass
