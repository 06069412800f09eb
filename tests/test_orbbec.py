"""The Orbbec driver's conversions on frames built the way the SDK gives them, and its errors.

The fakes below have pyorbbecsdk's method names (``get_color_frame``, ``get_depth_frame``, ``get_width``,
``get_height``, ``get_format``, ``get_data``, ``get_depth_scale``, ``get_timestamp_us``, ...) and return its
data layouts: ``get_data()`` is a flat uint8 array of the payload (colour in RGB / BGR / YUYV / MJPG ...,
depth as little-endian uint16 in the frame's depth scale, mm per unit). These tests need neither the SDK nor
a device (the driver's control flow runs against a stand-in for the pyorbbecsdk module); the ones that use
the real SDK (its own frames, AlignFilter, PlaybackDevice, device enumeration) skip without it. A real SDK
recording is played only when ``VBM_ORBBEC_BAG`` names one.
"""

import enum
import os
import subprocess
import sys
from types import SimpleNamespace

import cv2
import numpy as np
import pytest

from vbm.common.camera import CameraError, Intrinsics, check_frame
from vbm.execution.cameras.orbbec import (
    COLOR_FORMATS,
    DEPTH_FORMATS,
    align_frameset,
    color_to_rgb,
    depth_to_metres,
    format_name,
    frame_from_frameset,
    frame_stamp,
    intrinsics_from_param,
)

W, H = 4, 2
# (H, W, 3) RGB with every byte distinct, so a channel or pixel mix-up shows
RGB = np.arange(H * W * 3, dtype=np.uint8).reshape(H, W, 3) * 7 + 3
DEPTH_MM = np.array([[0, 1000, 1500, 2000], [250, 65535, 1, 500]], np.uint16)  # 0: no depth
STAMP_US = 1_234_567_891  # device clock
SYSTEM_US = 9_999_000_000  # host clock: never the stamp


class OBFormat(enum.Enum):
    """The SDK's OBFormat members used here (same names; the driver reads only ``.name``)."""

    YUYV = 0
    YUY2 = 1
    UYVY = 2
    NV12 = 3
    NV21 = 4
    MJPG = 5
    H264 = 6
    Y16 = 8
    I420 = 15
    RGB = 22
    BGR = 23
    BGRA = 25
    RGBA = 31


class FakeVideoFrame:
    """pyorbbecsdk's VideoFrame / ColorFrame: ``get_data()`` is the payload as a flat uint8 array."""

    def __init__(self, payload: bytes, fmt: OBFormat, width: int, height: int, timestamp_us: int = STAMP_US):
        self._payload, self._fmt, self._w, self._h, self._ts = bytes(payload), fmt, width, height, timestamp_us

    def get_data(self):
        return np.frombuffer(self._payload, np.uint8)  # read-only, like a view of the SDK's buffer

    def get_data_size(self):
        return len(self._payload)

    def get_format(self):
        return self._fmt

    def get_width(self):
        return self._w

    def get_height(self):
        return self._h

    def get_timestamp(self):  # ms
        return self._ts // 1000

    def get_timestamp_us(self):
        return self._ts

    def get_system_timestamp_us(self):
        return SYSTEM_US

    def get_global_timestamp_us(self):
        return 0


class FakeDepthFrame(FakeVideoFrame):
    """pyorbbecsdk's DepthFrame: Y16 payload and its value scale (mm per unit)."""

    def __init__(self, values: np.ndarray, scale: float, fmt: OBFormat = OBFormat.Y16, payload: bytes | None = None):
        h, w = values.shape
        super().__init__(values.astype("<u2").tobytes() if payload is None else payload, fmt, w, h)
        self._scale = scale

    def get_depth_scale(self):
        return self._scale


class FakeFrameSet:
    """pyorbbecsdk's FrameSet: ``get_color_frame()`` / ``get_depth_frame()`` are None when absent."""

    def __init__(self, color=None, depth=None):
        self._color, self._depth = color, depth

    def get_color_frame(self):
        return self._color

    def get_depth_frame(self):
        return self._depth

    def get_count(self):
        return sum(f is not None for f in (self._color, self._depth))

    def __len__(self):
        return self.get_count()


def colour_frame(fmt: str, rgb: np.ndarray = RGB) -> FakeVideoFrame:
    """The payload a device sends for ``rgb`` in format ``fmt`` (the RGB-family ones; YUV ones: see below)."""
    h, w, _ = rgb.shape
    if fmt == "RGB":
        payload = rgb.tobytes()
    elif fmt == "BGR":
        payload = rgb[..., ::-1].tobytes()
    elif fmt == "RGBA":
        payload = np.dstack([rgb, np.full((h, w), 255, np.uint8)]).tobytes()
    elif fmt == "BGRA":
        payload = np.dstack([rgb[..., ::-1], np.full((h, w), 255, np.uint8)]).tobytes()
    elif fmt == "MJPG":
        ok, jpg = cv2.imencode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 100])
        assert ok
        payload = jpg.tobytes()
    else:
        raise AssertionError(fmt)
    return FakeVideoFrame(payload, OBFormat[fmt], w, h)


def yuv_payload(fmt: str, y: np.ndarray, u: int, v: int) -> bytes:
    """The payload of luma ``y`` (H, W) with uniform chroma ``u``, ``v`` in the SDK's YUV layouts."""
    h, w = y.shape
    if fmt in ("YUYV", "YUY2", "UYVY"):
        px = np.empty((h, w, 2), np.uint8)
        luma, chroma = (0, 1) if fmt != "UYVY" else (1, 0)
        px[..., luma] = y
        px[:, 0::2, chroma], px[:, 1::2, chroma] = u, v
        return px.tobytes()
    quarter = (h // 2) * (w // 2)
    if fmt == "I420":
        return y.tobytes() + bytes([u]) * quarter + bytes([v]) * quarter
    pair = bytes([u, v]) if fmt == "NV12" else bytes([v, u])
    return y.tobytes() + pair * quarter


def bt601(y: np.ndarray, u: int, v: int) -> np.ndarray:
    """Video-range BT.601 YUV -> RGB, the reference the conversions are checked against."""
    yy, uu, vv = y.astype(np.float64) - 16, u - 128, v - 128
    rgb = np.stack([1.164 * yy + 1.596 * vv, 1.164 * yy - 0.813 * vv - 0.391 * uu, 1.164 * yy + 2.018 * uu], -1)
    return np.clip(np.round(rgb), 0, 255).astype(np.uint8)


def one_line_naming(exc_info, camera: str = "cam7") -> str:
    msg = str(exc_info.value)
    assert camera in msg and "\n" not in msg, msg
    return msg


# ------------------------------------------------------------------------------------------- colour
@pytest.mark.parametrize("fmt", ["RGB", "BGR", "RGBA", "BGRA"])
def test_rgb_family_formats_come_out_as_the_same_rgb(fmt):
    f = colour_frame(fmt)
    out = color_to_rgb(f.get_data(), format_name(f.get_format()), W, H)
    assert out.dtype == np.uint8 and out.shape == (H, W, 3) and out.flags.c_contiguous
    assert np.array_equal(out, RGB)
    assert not np.shares_memory(out, f.get_data())  # a copy: the SDK may reuse its buffer


@pytest.mark.parametrize("fmt", ["YUYV", "YUY2", "UYVY", "NV12", "NV21", "I420"])
def test_yuv_formats_black_white_and_colour(fmt):
    y = np.array([[16, 235, 128, 81], [60, 200, 16, 235]], np.uint8)
    grey = color_to_rgb(yuv_payload(fmt, y, 128, 128), fmt, W, H)
    assert grey[0, 0].tolist() == [0, 0, 0] and grey[0, 1].tolist() == [255, 255, 255]  # luma order kept
    assert (grey[..., 0] == grey[..., 1]).all() and (grey[..., 1] == grey[..., 2]).all()
    colour = color_to_rgb(yuv_payload(fmt, y, 90, 200), fmt, W, H)  # U != V: a chroma swap shows
    assert colour.shape == (H, W, 3) and colour.dtype == np.uint8
    assert np.abs(colour.astype(int) - bt601(y, 90, 200)).max() <= 1
    assert colour[0, 2].tolist() == bt601(y, 90, 200)[0, 2].tolist()


def test_mjpg_decodes_to_rgb():
    rgb = np.zeros((16, 32, 3), np.uint8)
    rgb[:, :16] = (200, 40, 10)  # two flat blocks on the JPEG's 16 x 16 grid: the round trip is near exact
    rgb[:, 16:] = (20, 90, 220)
    f = colour_frame("MJPG", rgb)
    out = color_to_rgb(f.get_data(), "MJPG", 32, 16)
    expected = cv2.cvtColor(cv2.imdecode(f.get_data(), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
    assert out.shape == (16, 32, 3) and out.dtype == np.uint8 and np.array_equal(out, expected)
    err = np.abs(out.astype(int) - rgb)  # away from the edge (the decoder blends chroma across it)
    assert err[:, :14].max() <= 3 and err[:, 18:].max() <= 3  # red stays red and blue blue: not BGR
    assert color_to_rgb(bytes(f.get_data()), OBFormat.MJPG, 32, 16).tolist() == out.tolist()  # bytes, enum


def test_bad_colour_input_is_a_one_line_error_naming_the_camera():
    good = RGB.tobytes()
    with pytest.raises(CameraError, match="RGB colour frame of 4 x 2 needs 24 bytes, got 23"):
        color_to_rgb(good[:-1], "RGB", W, H, camera_id="cam7")
    with pytest.raises(CameraError, match="YUYV colour frame of 4 x 2 needs 16 bytes, got 24") as e:
        color_to_rgb(good, "YUYV", W, H, camera_id="cam7")
    one_line_naming(e)
    with pytest.raises(CameraError, match="colour format H264 is not supported") as e:
        color_to_rgb(good, "H264", W, H, camera_id="cam7")
    assert "RGB" in one_line_naming(e) and "MJPG" in str(e.value)
    with pytest.raises(CameraError, match="does not decode as a JPEG") as e:
        color_to_rgb(b"\xff\xd8 not a jpeg", "MJPG", W, H, camera_id="cam7")
    one_line_naming(e)
    jpg = colour_frame("MJPG").get_data()  # a 4 x 2 JPEG in a frame that says 8 x 4
    with pytest.raises(CameraError, match="decodes to 4 x 2 but the frame says 8 x 4") as e:
        color_to_rgb(jpg, "MJPG", 8, 4, camera_id="cam7")
    one_line_naming(e)
    with pytest.raises(CameraError, match="even size") as e:
        color_to_rgb(b"\0" * 12, "NV12", 3, 2, camera_id="cam7")
    one_line_naming(e)


# ------------------------------------------------------------------------------------------- depth
def test_depth_in_the_frames_scale_becomes_float32_metres():
    raw = DEPTH_MM.astype("<u2").tobytes()
    d = depth_to_metres(np.frombuffer(raw, np.uint8), 1.0, W, H)  # get_data(): flat uint8
    assert d.dtype == np.float32 and d.shape == (H, W)
    assert d[0].tolist() == [0.0, 1.0, 1.5, 2.0] and d[1, 0] == np.float32(0.25)
    assert d[1, 1] == np.float32(65.535) and d[1, 2] == np.float32(0.001)
    # a depth scale of 0.1 (units of 0.1 mm) as the SDK reports it: a float32
    tenth = depth_to_metres((DEPTH_MM.astype(np.uint32) * 10).clip(0, 65535).astype(np.uint16), np.float32(0.1))
    assert tenth[0].tolist() == [0.0, 1.0, 1.5, 2.0] and tenth[1, 0] == np.float32(0.25)
    assert np.array_equal(depth_to_metres(raw, 1.0, W, H), d)  # bytes
    assert np.array_equal(depth_to_metres(DEPTH_MM, 1.0, W, H), d)  # an (H, W) uint16 array


def test_bad_depth_input_is_a_one_line_error_naming_the_camera():
    raw = DEPTH_MM.astype("<u2").tobytes()
    with pytest.raises(CameraError, match="depth frame of 4 x 2 needs 16 bytes, got 15") as e:
        depth_to_metres(raw[:-1], 1.0, W, H, camera_id="cam7")
    one_line_naming(e)
    with pytest.raises(CameraError, match="depth image is 4 x 2 but the frame says 2 x 4") as e:
        depth_to_metres(DEPTH_MM, 1.0, 2, 4, camera_id="cam7")
    one_line_naming(e)
    for scale in (0.0, -1.0, float("nan"), None):
        with pytest.raises(CameraError, match="depth scale must be a positive number") as e:
            depth_to_metres(raw, scale, W, H, camera_id="cam7")
        one_line_naming(e)
    with pytest.raises(CameraError, match="needs the frame's width and height"):
        depth_to_metres(raw, 1.0, camera_id="cam7")


# ------------------------------------------------------------------------------------------- intrinsics
def ob_intrinsic(fx=500.0, fy=501.0, cx=319.5, cy=239.25, width=640, height=480):
    """pyorbbecsdk's OBCameraIntrinsic (attributes fx, fy, cx, cy, width, height)."""
    return SimpleNamespace(fx=fx, fy=fy, cx=cx, cy=cy, width=width, height=height)


def test_intrinsics_from_the_colour_streams_camera_parameters():
    assert intrinsics_from_param(ob_intrinsic(), 640, 480) == Intrinsics(640, 480, 500.0, 501.0, 319.5, 239.25)
    # Pipeline.get_camera_param(): an OBCameraParam; its rgb_intrinsic is the colour camera's
    param = SimpleNamespace(rgb_intrinsic=ob_intrinsic(), depth_intrinsic=ob_intrinsic(fx=300.0, fy=300.0))
    assert intrinsics_from_param(param).fx == 500.0 and intrinsics_from_param(param).width == 640
    # calibrated at 640 x 480, streamed at 1280 x 960: scaled, pixel-centre convention kept
    assert intrinsics_from_param(ob_intrinsic(), 1280, 960) == Intrinsics(1280, 960, 1000.0, 1002.0, 639.5, 479.0)
    assert intrinsics_from_param(ob_intrinsic(width=0, height=0), 320, 240).shape == (240, 320)  # no size: the stream's


def test_bad_intrinsics_are_a_one_line_error_naming_the_camera():
    with pytest.raises(CameraError, match="not a calibration") as e:
        intrinsics_from_param(ob_intrinsic(fx=0.0), 640, 480, camera_id="cam7")
    one_line_naming(e)
    with pytest.raises(CameraError, match="no image size") as e:
        intrinsics_from_param(ob_intrinsic(width=0, height=0), camera_id="cam7")
    one_line_naming(e)
    with pytest.raises(CameraError, match="unreadable") as e:
        intrinsics_from_param(SimpleNamespace(fx=1.0), 640, 480, camera_id="cam7")
    one_line_naming(e)


# ------------------------------------------------------------------------------------------- framesets
@pytest.mark.parametrize("fmt", ["RGB", "BGR", "BGRA"])
def test_frame_from_an_aligned_frameset(fmt):
    fs = FakeFrameSet(colour_frame(fmt), FakeDepthFrame(DEPTH_MM, 1.0))
    intr = Intrinsics(W, H, 3.0, 3.0, 1.5, 0.5)
    f = frame_from_frameset(fs, "cam0", intr)
    assert f.camera_id == "cam0" and f.stamp == 1234.567891  # the colour frame's device time, s
    assert np.array_equal(f.rgb, RGB) and f.rgb.dtype == np.uint8
    assert f.depth.dtype == np.float32 and f.depth[0].tolist() == [0.0, 1.0, 1.5, 2.0]
    assert f.depth[1, 0] == np.float32(0.25) and f.depth[1, 1] == np.float32(65.535)
    assert check_frame(f, intr) == 0  # the camera contract holds


def test_frame_from_yuyv_and_mjpg_framesets_with_a_fine_depth_scale():
    y = np.array([[16, 235, 128, 81], [60, 200, 16, 235]], np.uint8)
    depth = FakeDepthFrame((DEPTH_MM.astype(np.uint32) * 10).clip(0, 65535).astype(np.uint16), np.float32(0.1))
    yuyv = FakeVideoFrame(yuv_payload("YUYV", y, 90, 200), OBFormat.YUYV, W, H)
    f = frame_from_frameset(FakeFrameSet(yuyv, depth), "cam0")
    assert np.array_equal(f.rgb, color_to_rgb(yuv_payload("YUYV", y, 90, 200), "YUYV", W, H))
    assert f.rgb[0, 0].tolist() == bt601(y, 90, 200)[0, 0].tolist()
    assert f.depth[0].tolist() == [0.0, 1.0, 1.5, 2.0]
    mjpg = colour_frame("MJPG")
    f = frame_from_frameset(FakeFrameSet(mjpg, depth), "cam0")
    assert np.array_equal(f.rgb, cv2.cvtColor(cv2.imdecode(mjpg.get_data(), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB))


def test_the_stamp_is_the_device_clock_in_seconds():
    assert frame_stamp(FakeVideoFrame(b"", OBFormat.RGB, 1, 1, timestamp_us=2_500_000)) == 2.5
    ms_only = SimpleNamespace(get_timestamp=lambda: 1500)  # a frame with only the millisecond stamp
    assert frame_stamp(ms_only) == 1.5


def test_bad_framesets_are_a_one_line_error_naming_the_camera():
    depth, colour = FakeDepthFrame(DEPTH_MM, 1.0), colour_frame("RGB")
    cases = [
        (FakeFrameSet(None, depth), "no colour frame"),
        (FakeFrameSet(colour, None), "no depth frame"),
        (FakeFrameSet(FakeVideoFrame(RGB.tobytes()[:-3], OBFormat.RGB, W, H), depth), "needs 24 bytes, got 21"),
        (FakeFrameSet(FakeVideoFrame(RGB.tobytes(), OBFormat.H264, W, H), depth), "H264 is not supported"),
        (FakeFrameSet(colour, FakeDepthFrame(DEPTH_MM[:, :2], 1.0)), "depth is 2 x 2 but colour is 4 x 2"),
        (FakeFrameSet(colour, FakeDepthFrame(DEPTH_MM, 1.0, payload=b"\0" * 15)), "needs 16 bytes, got 15"),
        (FakeFrameSet(colour, FakeDepthFrame(DEPTH_MM, 1.0, fmt=OBFormat.RGB)), "depth format RGB is not 16-bit"),
        (FakeFrameSet(colour, FakeDepthFrame(DEPTH_MM, 0.0)), "depth scale must be a positive"),
    ]
    for fs, what in cases:
        with pytest.raises(CameraError, match=what) as e:
            frame_from_frameset(fs, "cam7")
        one_line_naming(e)
    with pytest.raises(CameraError, match="frame is 4 x 2 but the intrinsics say 8 x 4") as e:
        frame_from_frameset(FakeFrameSet(colour, depth), "cam7", Intrinsics(8, 4, 5.0, 5.0, 3.5, 1.5))
    one_line_naming(e)


# ------------------------------------------------------------------------------------------- alignment
class FakeAlignFilter:
    """pyorbbecsdk's AlignFilter(align_to_stream=COLOR_STREAM): ``process(frameset)`` -> a frameset whose depth
    is resampled into the colour image (here: nearest neighbour, the depth camera at half the colour size)."""

    def __init__(self, mode: str = "align"):
        self.mode, self.calls = mode, 0

    def process(self, fs):
        self.calls += 1
        if self.mode == "nothing":
            return None
        if self.mode == "raise":
            raise RuntimeError("Intrinsics for the input stream profile is not found.\nsecond line")
        c, d = fs.get_color_frame(), fs.get_depth_frame()
        raw = np.frombuffer(bytes(d.get_data()), "<u2").reshape(d.get_height(), d.get_width())
        up = raw.repeat(c.get_height() // d.get_height(), 0).repeat(c.get_width() // d.get_width(), 1)
        out = FakeFrameSet(c, FakeDepthFrame(up, d.get_depth_scale()))
        if self.mode == "frame":  # a plain Frame that is cast to the frameset it holds
            return SimpleNamespace(as_frame_set=lambda: out)
        return out


def test_depth_is_aligned_to_colour_before_conversion():
    small = np.array([[1000, 2000]], np.uint16)  # a 2 x 1 depth image under a 4 x 2 colour one
    fs = FakeFrameSet(colour_frame("RGB"), FakeDepthFrame(small, 1.0))
    with pytest.raises(CameraError, match="not aligned to colour"):
        frame_from_frameset(fs, "cam0")
    for mode in ("align", "frame"):
        f = frame_from_frameset(align_frameset(fs, FakeAlignFilter(mode), "cam0"), "cam0")
        assert f.depth.tolist() == [[1.0, 1.0, 2.0, 2.0], [1.0, 1.0, 2.0, 2.0]] and np.array_equal(f.rgb, RGB)
    assert align_frameset(fs, FakeAlignFilter("nothing"), "cam0") is None  # not yet: the caller waits on
    with pytest.raises(CameraError, match="AlignFilter failed: Intrinsics for the input stream") as e:
        align_frameset(fs, FakeAlignFilter("raise"), "cam7")
    one_line_naming(e)


def test_the_conversions_need_neither_the_sdk_nor_opencv_to_import():
    code = (
        "import sys; sys.modules['pyorbbecsdk'] = None\n"
        "import numpy as np\n"
        "from vbm.execution.cameras import orbbec\n"
        "assert 'cv2' not in sys.modules\n"
        "rgb = orbbec.color_to_rgb(bytes(range(24)), 'BGR', 4, 2)\n"
        "assert rgb[0, 0].tolist() == [2, 1, 0] and 'cv2' not in sys.modules\n"
        "assert orbbec.depth_to_metres(np.array([[1500]], np.uint16), 1.0)[0, 0] == 1.5\n"
        "try:\n"
        "    orbbec.OrbbecCamera('cam0')\n"
        "except orbbec.CameraError as exc:\n"
        "    print(exc)\n"
    )
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert res.returncode == 0, res.stderr[-2000:]
    assert res.stdout.strip() == (
        "cam0: the Orbbec driver needs pyorbbecsdk: pip install --no-deps pyorbbecsdk2==2.1.2"
    )


# ------------------------------------------------------------------------------------------- the driver's flow
# OrbbecCamera's control flow (profile choice, warm-up, timeouts, looping, errors) against a stand-in for the
# pyorbbecsdk module: the SDK's class and method names, scripted framesets (already aligned). The SDK's own
# device and playback paths run only with hardware or VBM_ORBBEC_BAG (below).
class FakeOBError(Exception):
    """pyorbbecsdk.OBError"""


class FakeProfile:
    """pyorbbecsdk's VideoStreamProfile."""

    def __init__(self, fmt: OBFormat, width=W, height=H, fps=30, intrinsic=None):
        self.fmt, self.w, self.h, self.fps = fmt, width, height, fps
        self.intrinsic = intrinsic or ob_intrinsic(3.0, 3.0, 1.5, 0.5, width, height)

    def get_format(self):
        return self.fmt

    def get_width(self):
        return self.w

    def get_height(self):
        return self.h

    def get_fps(self):
        return self.fps

    def get_intrinsic(self):
        return self.intrinsic

    def as_video_stream_profile(self):
        return self


class FakeProfileList:
    """pyorbbecsdk's StreamProfileList: 0 (and UNKNOWN_FORMAT) match anything; no match raises OBError."""

    def __init__(self, profiles):
        self.profiles = profiles

    def get_video_stream_profile(self, width=0, height=0, format=None, fps=0):  # noqa: A002 - the SDK's name
        for p in self.profiles:
            if all(
                want in (0, None, got) for want, got in ((width, p.w), (height, p.h), (format, p.fmt), (fps, p.fps))
            ):
                return p
        raise FakeOBError("Invalid input, No matched video stream profile found!")

    def get_default_video_stream_profile(self):
        if not self.profiles:
            raise FakeOBError("No stream profile found")
        return self.profiles[0]


def fake_frameset(i: int, depth_values: np.ndarray = DEPTH_MM) -> FakeFrameSet:
    """Frameset number ``i``: its stamp is i ms."""
    colour = FakeVideoFrame(RGB.tobytes(), OBFormat.RGB, W, H, timestamp_us=i * 1000)
    return FakeFrameSet(colour, FakeDepthFrame(depth_values, 1.0))


def fake_sdk(framesets, colour_profiles=None, devices=("AB123",)):
    """A stand-in pyorbbecsdk: a Pipeline that plays ``framesets`` (a PlaybackDevice's end: STOPPED, and
    starting again rewinds, as the SDK does), on a device or a recording."""
    log = {"started": 0, "stopped": 0, "enabled": [], "sync": False, "devices": list(devices)}

    class Playback:
        def __init__(self, path, preset_path=""):
            if "junk" in path:
                raise RuntimeError("Error reading version line")
            self.status = "STOPPED"

        def get_playback_status(self):
            return self.status

    class Pipeline:
        def __init__(self, device=None):
            self.device, self.i = device, 0

        def get_stream_profile_list(self, sensor):
            if sensor == "COLOR_SENSOR":
                return FakeProfileList(colour_profiles or [FakeProfile(OBFormat.RGB)])
            return FakeProfileList([FakeProfile(OBFormat.Y16)])

        def enable_frame_sync(self):
            log["sync"] = True

        def start(self, config):
            log["started"] += 1
            log["enabled"] = [p.get_format().name for p in config.profiles]
            self.i = 0
            if isinstance(self.device, Playback):
                self.device.status = "PLAYING"

        def stop(self):
            log["stopped"] += 1

        def wait_for_frames(self, timeout_ms):
            if self.i < len(framesets):
                self.i += 1
                return framesets[self.i - 1]
            if isinstance(self.device, Playback):
                self.device.status = "STOPPED"
            return None

        def get_camera_param(self):
            raise FakeOBError("no calibration")

    class Config:
        def __init__(self):
            self.profiles = []

        def enable_stream(self, profile):
            self.profiles.append(profile)

        def set_frame_aggregate_output_mode(self, mode):
            pass

    class DeviceList:
        def get_count(self):
            return len(log["devices"])

        def get_device_by_index(self, i):
            return SimpleNamespace(get_device_info=lambda: SimpleNamespace(get_serial_number=lambda: devices[i]))

        def get_device_by_serial_number(self, serial):
            if serial not in log["devices"]:
                raise FakeOBError(f"Device not found by serial number: {serial}")
            return self.get_device_by_index(log["devices"].index(serial))

        def get_device_serial_number_by_index(self, i):
            return log["devices"][i]

    class Align:
        def __init__(self, align_to_stream):
            assert align_to_stream == "COLOR_STREAM"

        def process(self, fs):
            return fs  # the scripted framesets are aligned already

    names = SimpleNamespace
    sdk = SimpleNamespace(
        OBError=FakeOBError,
        OBFormat=OBFormat,
        OBSensorType=names(COLOR_SENSOR="COLOR_SENSOR", DEPTH_SENSOR="DEPTH_SENSOR"),
        OBStreamType=names(COLOR_STREAM="COLOR_STREAM"),
        OBFrameAggregateOutputMode=names(FULL_FRAME_REQUIRE="FULL_FRAME_REQUIRE"),
        OBPlaybackStatus=names(STOPPED="STOPPED", PLAYING="PLAYING"),
        Context=lambda: SimpleNamespace(query_devices=DeviceList),
        Pipeline=Pipeline,
        PlaybackDevice=Playback,
        Config=Config,
        AlignFilter=Align,
        log=log,
    )
    return sdk


@pytest.fixture
def recording(tmp_path):
    path = tmp_path / "cam0.bag"
    path.write_bytes(b"a recording")
    return path


def test_driver_drops_the_warmup_and_plays_a_recording_once_or_looping(monkeypatch, recording):
    from vbm.execution.cameras.orbbec import OrbbecCamera

    sdk = fake_sdk([fake_frameset(i) for i in range(6)])
    monkeypatch.setitem(sys.modules, "pyorbbecsdk", sdk)
    cam = OrbbecCamera("cam0", file=recording, repeat=False, warmup=2, timeout_s=1.0)
    assert cam.intrinsics == Intrinsics(W, H, 3.0, 3.0, 1.5, 0.5) and sdk.log["enabled"] == ["RGB", "Y16"]
    got = list(cam.frames(10))
    assert [f.stamp for f in got] == [0.002, 0.003, 0.004, 0.005]  # the first 2 dropped; then the end
    assert all(np.array_equal(f.rgb, RGB) and f.depth[0, 2] == np.float32(1.5) for f in got)
    assert list(cam.frames(3)) == []  # over, at once: no wait for the timeout
    cam.close()
    cam.close()
    assert sdk.log["stopped"] == 1
    cam = OrbbecCamera("cam0", file=recording, repeat=True, warmup=2, timeout_s=1.0)
    stamps = [f.stamp for f in cam.frames(7)]
    assert stamps == [0.002, 0.003, 0.004, 0.005, 0.0, 0.001, 0.002]  # looped: played again from the start
    assert sdk.log["started"] == 2 + 1  # the first camera's start, the second's and its replay


def test_driver_picks_a_format_it_reads_from_a_live_device(monkeypatch):
    from vbm.execution.cameras.orbbec import OrbbecCamera

    offered = [FakeProfile(OBFormat.H264), FakeProfile(OBFormat.MJPG), FakeProfile(OBFormat.YUYV, 8, 4)]
    sdk = fake_sdk([fake_frameset(i) for i in range(3)], colour_profiles=offered, devices=("XY9", "AB123"))
    monkeypatch.setitem(sys.modules, "pyorbbecsdk", sdk)
    cam = OrbbecCamera("cam0", serial="AB123", width=W, height=H, warmup=0)
    assert cam.serial == "AB123" and cam.color_format == "MJPG" and sdk.log["sync"]
    assert sdk.log["enabled"] == ["MJPG", "Y16"]
    cam.close()
    with pytest.raises(CameraError, match=r"no Orbbec device with serial ZZ \(found: XY9, AB123\)") as e:
        OrbbecCamera("cam7", serial="ZZ")
    one_line_naming(e)
    with pytest.raises(CameraError, match="offers no colour stream at 640 x 480 @ 30 fps") as e:
        OrbbecCamera("cam7")
    one_line_naming(e)
    sdk.log["devices"] = []
    with pytest.raises(CameraError, match="no Orbbec device found") as e:
        OrbbecCamera("cam7")
    one_line_naming(e)


def test_driver_timeouts_end_quietly_or_with_the_reason(monkeypatch, recording):
    from vbm.execution.cameras.orbbec import OrbbecCamera

    sdk = fake_sdk([])  # a device that delivers nothing
    monkeypatch.setitem(sys.modules, "pyorbbecsdk", sdk)
    cam = OrbbecCamera("cam7", width=W, height=H, timeout_s=0.2, warmup=1)
    assert list(cam.frames(2)) == []  # nothing for a whole timeout: fewer frames, like the RealSense driver
    unaligned = [fake_frameset(i, DEPTH_MM[:, :2]) for i in range(1000)]  # framesets, none usable
    monkeypatch.setitem(sys.modules, "pyorbbecsdk", fake_sdk(unaligned))
    cam = OrbbecCamera("cam7", width=W, height=H, timeout_s=0.2, warmup=0)
    with pytest.raises(CameraError, match="depth is 2 x 2 but colour is 4 x 2.*no usable frame for 0.2 s") as e:
        list(cam.frames(2))
    one_line_naming(e)
    junk = recording.with_name("junk.bag")
    junk.write_bytes(b"not a recording")
    with pytest.raises(CameraError, match="the Orbbec SDK cannot open recording .*junk.bag: Error reading") as e:
        OrbbecCamera("cam7", file=junk)
    one_line_naming(e)


# ------------------------------------------------------------------------------------------- the SDK
# The tests that use the real SDK run in a process of their own (test_the_real_sdk_in_its_own_process): SDK
# objects left to the garbage collector of a long test process have crashed it later, inside pybullet.
SDK_PROCESS = "VBM_ORBBEC_SDK_PROCESS"


def test_the_real_sdk_in_its_own_process():
    if os.environ.get(SDK_PROCESS):
        pytest.skip("this is that process")
    pytest.importorskip(
        "pyorbbecsdk", reason="pyorbbecsdk is not installed (pip install --no-deps pyorbbecsdk2==2.1.2)"
    )
    cmd = [sys.executable, "-m", "pytest", "-o", "addopts=", "-p", "no:cacheprovider", __file__, "-k", "test_sdk_"]
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=120, env={**os.environ, SDK_PROCESS: "1"})
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-2000:]
    assert " 5 passed" in res.stdout and "failed" not in res.stdout, res.stdout[-2000:]  # 1 skip: no recording


@pytest.fixture(scope="module")
def ob():
    if not os.environ.get(SDK_PROCESS):
        pytest.skip("uses the real SDK: runs in test_the_real_sdk_in_its_own_process")
    sdk = pytest.importorskip(
        "pyorbbecsdk", reason="pyorbbecsdk is not installed (pip install --no-deps pyorbbecsdk2==2.1.2)"
    )
    sdk.Context.set_logger_to_file(sdk.OBLogLevel.NONE, "")  # the SDK would write ./Log into the repository
    return sdk


def test_sdk_format_names_are_the_sdks(ob):
    members = set(ob.OBFormat.__members__)
    assert set(COLOR_FORMATS) <= members and set(DEPTH_FORMATS) <= members
    assert {m.name for m in OBFormat} <= members  # the fakes use the SDK's names
    assert format_name(ob.OBFormat.YUYV) == "YUYV" and format_name(ob.OBFormat.MJPG) == "MJPG"


def test_sdk_frames_made_by_the_sdk_convert_the_same(ob):
    """The SDK's own frame objects (Frame.create_video_frame, a FrameSet): the layouts the fakes assume."""
    depth = ob.Frame.create_video_frame(ob.OBFrameType.DEPTH_FRAME, ob.OBFormat.Y16, W, H)
    depth.update_data((DEPTH_MM.astype(np.uint32) * 10).clip(0, 65535).astype("<u2").tobytes())
    depth.as_depth_frame().set_value_scale(0.1)
    colour = ob.Frame.create_video_frame(ob.OBFrameType.COLOR_FRAME, ob.OBFormat.BGR, W, H)
    colour.update_data(RGB[..., ::-1].tobytes())
    ob.Frame.set_frame_device_timestamp_us(colour, STAMP_US)
    fs = ob.Frame.create_frame_set()
    fs.push_frame(depth)
    fs.push_frame(colour)
    assert fs.get_color_frame().get_data().dtype == np.uint8 and fs.get_color_frame().get_data().ndim == 1
    f = frame_from_frameset(fs, "cam0")
    assert np.array_equal(f.rgb, RGB) and f.stamp == 1234.567891
    assert f.depth[0].tolist() == [0.0, 1.0, 1.5, 2.0] and f.depth[1, 0] == np.float32(0.25)
    only_colour = ob.Frame.create_frame_set()
    only_colour.push_frame(colour)
    with pytest.raises(CameraError, match="no depth frame"):
        frame_from_frameset(only_colour, "cam7")
    # the SDK's AlignFilter on frames without a calibration: its error, one line, naming the camera
    align = ob.AlignFilter(align_to_stream=ob.OBStreamType.COLOR_STREAM)
    with pytest.raises(CameraError, match="AlignFilter failed") as e:
        align_frameset(fs, align, "cam7", (RuntimeError, ob.OBError))
    one_line_naming(e)


def test_sdk_the_sdks_align_filter_registers_depth_to_colour(ob):
    """The SDK's own AlignFilter on SDK frames whose profiles carry a calibration (intrinsics, identity
    extrinsics): depth at half the colour size comes out in the colour image, then converts."""

    def intrinsic(w, h, f):
        i = ob.OBCameraIntrinsic()
        i.fx, i.fy, i.cx, i.cy, i.width, i.height = f, f, (w - 1) / 2, (h - 1) / 2, w, h
        return i

    cw, ch = 16, 12
    depth = ob.Frame.create_video_frame(ob.OBFrameType.DEPTH_FRAME, ob.OBFormat.Y16, cw // 2, ch // 2)
    depth.update_data(np.full((ch // 2, cw // 2), 15000, "<u2").tobytes())  # 1.5 m in units of 0.1 mm
    depth.as_depth_frame().set_value_scale(0.1)
    colour = ob.Frame.create_video_frame(ob.OBFrameType.COLOR_FRAME, ob.OBFormat.RGB, cw, ch)
    colour.update_data(np.full((ch, cw, 3), (10, 200, 30), np.uint8).tobytes())
    ob.Frame.set_frame_device_timestamp_us(colour, STAMP_US)
    dp, cp = depth.get_stream_profile().as_video_stream_profile(), colour.get_stream_profile().as_video_stream_profile()
    dp.set_intrinsic(intrinsic(cw // 2, ch // 2, 10.0))
    cp.set_intrinsic(intrinsic(cw, ch, 20.0))
    dp.set_distortion(ob.OBCameraDistortion())
    cp.set_distortion(ob.OBCameraDistortion())
    same = ob.OBExtrinsic()
    same.rot, same.transform = np.eye(3, dtype=np.float32), np.zeros(3, np.float32)
    dp.bind_extrinsic_to(cp, same)
    fs = ob.Frame.create_frame_set()
    fs.push_frame(depth)
    fs.push_frame(colour)
    with pytest.raises(CameraError, match="depth is 8 x 6 but colour is 16 x 12"):
        frame_from_frameset(fs, "cam0")  # not aligned yet
    align = ob.AlignFilter(align_to_stream=ob.OBStreamType.COLOR_STREAM)
    f = frame_from_frameset(align_frameset(fs, align, "cam0", (RuntimeError, ob.OBError)), "cam0")
    assert f.depth.shape == (ch, cw) and f.depth.dtype == np.float32 and f.stamp == 1234.567891
    valid = f.depth > 0
    assert valid.mean() > 0.8 and (f.depth[valid] == np.float32(1.5)).all()  # the SDK leaves an edge unfilled
    assert (f.rgb == (10, 200, 30)).all()


def test_sdk_bad_driver_input_is_a_clear_error(ob, tmp_path):
    from vbm.execution.cameras.orbbec import OrbbecCamera

    missing = tmp_path / "missing.bag"
    with pytest.raises(CameraError, match="no Orbbec SDK recording at") as e:
        OrbbecCamera("cam7", file=missing)
    assert str(missing) in one_line_naming(e)
    junk = tmp_path / "junk.bag"
    junk.write_bytes(b"not a recording")
    with pytest.raises(CameraError, match="the Orbbec SDK cannot open recording") as e:
        OrbbecCamera("cam7", file=junk)
    assert str(junk) in one_line_naming(e)


def test_sdk_a_live_device_with_none_attached_is_a_clear_error(ob):
    from vbm.execution.cameras.orbbec import OrbbecCamera

    ctx = ob.Context()  # held: each first Context costs the SDK a second to enumerate and one to tear down
    if ctx.query_devices().get_count() > 0:
        pytest.skip("an Orbbec device is attached: this test needs none")
    with pytest.raises(CameraError, match="no Orbbec device found") as e:
        OrbbecCamera("cam7", timeout_s=1.0)
    one_line_naming(e)
    with pytest.raises(CameraError, match=r"no Orbbec device found \(looking for serial AB123\)") as e:
        OrbbecCamera("cam7", serial="AB123", timeout_s=1.0)
    one_line_naming(e)


def test_sdk_driver_plays_an_sdk_recording(ob):
    bag = os.environ.get("VBM_ORBBEC_BAG")
    if not bag:
        pytest.skip(
            "no Orbbec SDK recording available: set VBM_ORBBEC_BAG to a .bag written by the SDK's RecordDevice "
            "(colour + depth) to play it through the driver"
        )
    from vbm.execution.cameras.orbbec import OrbbecCamera

    cam = OrbbecCamera("cam0", file=bag, warmup=2)
    try:
        intr = cam.intrinsics
        got = list(cam.frames(3))
    finally:
        cam.close()
    assert len(got) == 3
    for f in got:
        assert f.rgb.shape == (intr.height, intr.width, 3) and f.depth.shape == intr.shape
        assert f.depth.dtype == np.float32 and np.isfinite(f.depth).all() and (f.depth >= 0).all()
        assert (f.depth > 0).any() and check_frame(f, intr) == 0 and np.isfinite(f.stamp)
