"""Device controls of the camera drivers (issue 26, item 5) and ``vbm-camera --layout``.

``vbm-camera realsense|orbbec --list`` (text and ``--json``; no device, one, two; the SDK not installed), the
driver options (``--option NAME=VALUE``: checked before the device opens, then set on the device with the SDK's
own enums and values, or refused in one line), and the preview topics in a driver's layout over zenoh.

The SDKs are replaced by fakes of exactly the API surface the drivers call (pyrealsense2 2.59: ``rs.context``,
``rs.option``, ``rs.rs400_visual_preset``, ``rs.camera_info``, a stereo module's options interface; pyorbbecsdk
2.1: ``Context``, ``DeviceList``, ``DeviceInfo``, ``Device`` properties, presets and work modes), put in
``sys.modules``; the enum values are the real wheels' (``rs400_visual_preset.high_accuracy == 3`` ...).
"""

from __future__ import annotations

import enum
import json
import sys
import threading
import time
from types import SimpleNamespace

import numpy as np
import pytest
from typer.testing import CliRunner

from vbm.common import registry
from vbm.common.camera import CameraError, Intrinsics, RGBDFrame
from vbm.execution.cameras.cli import app
from vbm.execution.cameras.controls import DeviceInfo, OptionError, device_table, parse_pairs, short
from vbm.execution.cameras.orbbec_options import OrbbecOptions
from vbm.execution.cameras.realsense_options import RealSenseOptions


def run(*args: str):
    return CliRunner().invoke(app, list(args))


def one_line_error(res, code: int = 2) -> str:
    """The command failed with ``code`` and exactly one line on stderr (``error: ...``); that line."""
    assert res.exit_code == code, (res.exit_code, res.output, res.exception)
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), res.stderr
    return lines[0]


# ------------------------------------------------------------------------------------------ fake pyrealsense2
class Option(enum.Enum):
    """rs.option (the members the driver uses)."""

    visual_preset = "Visual Preset"
    emitter_enabled = "Emitter Enabled"
    laser_power = "Laser Power"
    exposure = "Exposure"
    enable_auto_exposure = "Enable Auto Exposure"


class VisualPreset(enum.IntEnum):
    """rs.rs400_visual_preset, with pyrealsense2 2.59's values."""

    custom = 0
    default = 1
    hand = 2
    high_accuracy = 3
    high_density = 4
    medium_density = 5
    remove_ir_pattern = 6
    edge_enhancement = 7


PRESET_TEXT = {p.value: p.name.replace("_", " ").title() for p in VisualPreset}


class CameraInfo(enum.Enum):
    name = 0
    serial_number = 1
    firmware_version = 2
    usb_type_descriptor = 3
    product_line = 4


class FakeStereoModule:
    """A D435's stereo module: its option ranges (min, max, step); every set_option recorded."""

    def __init__(self, refuse: str | None = None, preset_max: int = 5):
        self.ranges = {
            Option.visual_preset: (0, preset_max, 1),
            Option.emitter_enabled: (0, 1, 1),
            Option.laser_power: (0, 360, 30),
            Option.exposure: (1, 165000, 1),
            Option.enable_auto_exposure: (0, 1, 1),
        }
        self.calls: list[tuple[Option, float]] = []
        self.refuse = refuse

    def supports(self, opt):
        return opt in self.ranges

    def get_option_range(self, opt):
        lo, hi, step = self.ranges[opt]
        return SimpleNamespace(min=float(lo), max=float(hi), step=float(step), default=float(lo))

    def set_option(self, opt, value):
        assert isinstance(value, float)  # the binding takes a float
        if opt.name == self.refuse:
            raise RuntimeError(
                f"set_xu(ctrl=1) failed!\n Last Error: Input/output error (errno 5)   for {opt.value} " + "x" * 300
            )
        self.calls.append((opt, value))

    def get_option_value_description(self, opt, value):
        return PRESET_TEXT[int(value)] if opt is Option.visual_preset else str(value)

    def get_depth_scale(self):
        return 0.001


class FakeRSDevice:
    def __init__(self, serial, name="Intel RealSense D435", fw="5.16.0.1", usb="3.2", sensor=None):
        self.info = {
            CameraInfo.serial_number: serial,
            CameraInfo.name: name,
            CameraInfo.firmware_version: fw,
            CameraInfo.product_line: "D400",
        }
        if usb:
            self.info[CameraInfo.usb_type_descriptor] = usb
        self.sensor = sensor or FakeStereoModule()

    def supports(self, info):
        return info in self.info

    def get_info(self, info):
        if info not in self.info:
            raise RuntimeError("object doesn't support the camera info")
        return self.info[info]

    def first_depth_sensor(self):
        return self.sensor


def fake_rs(devices=()):
    """A stand-in pyrealsense2: ``rs.context().query_devices()`` gives ``devices``; a pipeline opens the first
    (or the one by serial) and streams nothing (the driver's warm-up off in these tests)."""
    log = {"contexts": 0, "started": 0, "stopped": 0}

    def context():
        log["contexts"] += 1
        return SimpleNamespace(query_devices=lambda: list(devices))

    class Config:
        def __init__(self):
            self.serial = None

        def enable_device(self, serial):
            self.serial = serial

        def enable_stream(self, *args):
            pass

    intr = SimpleNamespace(
        width=64, height=48, fx=50.0, fy=50.0, ppx=32.0, ppy=24.0, model=Distortion.none, coeffs=[0.0] * 5
    )
    stream = SimpleNamespace(
        fps=lambda: 30, as_video_stream_profile=lambda: SimpleNamespace(get_intrinsics=lambda: intr)
    )

    class Pipeline:
        def start(self, cfg):
            found = [d for d in devices if cfg.serial in (None, d.info[CameraInfo.serial_number])]
            if not found:
                raise RuntimeError("No device connected")
            log["started"] += 1
            return SimpleNamespace(get_device=lambda: found[0], get_stream=lambda s: stream)

        def stop(self):
            log["stopped"] += 1

        def wait_for_frames(self, timeout_ms):
            raise RuntimeError("Frame didn't arrive within 5000")

    return SimpleNamespace(
        context=context,
        option=Option,
        rs400_visual_preset=VisualPreset,
        camera_info=CameraInfo,
        config=Config,
        pipeline=Pipeline,
        align=lambda stream: SimpleNamespace(process=lambda fs: fs),
        stream=SimpleNamespace(depth="depth", color="color"),
        format=SimpleNamespace(z16="z16", rgb8="rgb8", bgr8="bgr8"),
        distortion=Distortion,
        log=log,
    )


class Distortion(enum.Enum):
    none = 0
    modified_brown_conrady = 1
    inverse_brown_conrady = 2
    ftheta = 3
    brown_conrady = 4
    kannala_brandt4 = 5


# ------------------------------------------------------------------------------------------ fake pyorbbecsdk
class FakeOBError(Exception):
    """pyorbbecsdk.OBError"""


class PropertyID(enum.Enum):
    """pyorbbecsdk.OBPropertyID (the members the driver uses, with the SDK's numbers)."""

    OB_PROP_LDP_BOOL = 2
    OB_PROP_LASER_BOOL = 3
    OB_PROP_LASER_POWER_LEVEL_CONTROL_INT = 99
    OB_PROP_LASER_CONTROL_INT = 182
    OB_PROP_DEPTH_AUTO_EXPOSURE_BOOL = 2016
    OB_PROP_DEPTH_EXPOSURE_INT = 2017


class Permission(enum.Enum):
    PERMISSION_DENY = 0
    PERMISSION_READ = 1
    PERMISSION_WRITE = 2
    PERMISSION_READ_WRITE = 3


class FakeOBDevice:
    """A Gemini 2 L: its properties (int ranges), presets and depth work modes; every change recorded."""

    def __init__(self, serial, name="Orbbec Gemini 2 L", fw="1.4.60", conn="USB3.1", props=None, busy=False):
        self.serial, self.name, self.fw, self.conn, self.busy = serial, name, fw, conn, busy
        self.props = props or {
            PropertyID.OB_PROP_LASER_BOOL: None,
            PropertyID.OB_PROP_LDP_BOOL: None,
            PropertyID.OB_PROP_LASER_POWER_LEVEL_CONTROL_INT: (1, 6, 1),
            PropertyID.OB_PROP_DEPTH_AUTO_EXPOSURE_BOOL: None,
            PropertyID.OB_PROP_DEPTH_EXPOSURE_INT: (20, 30000, 1),
        }
        self.presets = ["Default", "Hand", "High Accuracy", "High Density", "Medium Density"]
        self.modes = ["Unbinned Dense Default", "Binned Sparse Default"]
        self.calls: list[tuple] = []

    def get_device_info(self):
        return SimpleNamespace(
            get_serial_number=lambda: self.serial,
            get_name=lambda: self.name,
            get_firmware_version=lambda: self.fw,
            get_connection_type=lambda: self.conn,
        )

    def is_property_supported(self, pid, permission):
        assert permission is Permission.PERMISSION_WRITE
        return pid in self.props

    def set_bool_property(self, pid, value):
        assert isinstance(value, bool) and pid in self.props
        self.calls.append(("bool", pid, value))

    def set_int_property(self, pid, value):
        assert isinstance(value, int) and pid in self.props
        if pid is PropertyID.OB_PROP_DEPTH_EXPOSURE_INT and value == 12345:
            raise FakeOBError("setIntProperty: write failed, property OB_PROP_DEPTH_EXPOSURE_INT\nstatus: busy")
        self.calls.append(("int", pid, value))

    def get_int_property_range(self, pid):
        lo, hi, step = self.props[pid]
        return SimpleNamespace(min=lo, max=hi, step=step, current=lo, default_value=lo)

    def get_available_preset_list(self):
        names = self.presets
        return SimpleNamespace(get_count=lambda: len(names), get_name_by_index=lambda i: names[i])

    def load_preset(self, name):
        self.calls.append(("preset", name))

    def get_depth_work_mode_list(self):
        modes = [SimpleNamespace(name=n) for n in self.modes]
        return SimpleNamespace(get_count=lambda: len(modes), get_depth_work_mode_by_index=lambda i: modes[i])

    def set_depth_work_mode(self, name):
        self.calls.append(("work_mode", name))


def fake_ob(devices=()):
    """A stand-in pyorbbecsdk: ``Context().query_devices()`` lists ``devices``; opening a pipeline fails (these
    tests stop at the options, which are set before it)."""
    log = {"contexts": 0, "console": None, "pipelines": 0}

    class DeviceList:
        def get_count(self):
            return len(devices)

        def get_device_by_index(self, i):
            if devices[i].busy:
                raise FakeOBError("uvc_open failed: Device or resource busy")
            return devices[i]

        def get_device_by_serial_number(self, serial):
            for d in devices:
                if d.serial == serial:
                    return d
            raise FakeOBError(f"Device not found by serial number: {serial}")

        def get_device_serial_number_by_index(self, i):
            return devices[i].serial

        def get_device_name_by_index(self, i):
            return devices[i].name

        def get_device_connection_type_by_index(self, i):
            return devices[i].conn

    class Context:
        def __init__(self):
            log["contexts"] += 1

        def query_devices(self):
            return DeviceList()

        @staticmethod
        def set_logger_to_console(level):
            log["console"] = level

    def pipeline(device=None):
        log["pipelines"] += 1
        raise FakeOBError("this stand-in SDK streams nothing")

    return SimpleNamespace(
        OBError=FakeOBError,
        OBPropertyID=PropertyID,
        OBPermissionType=Permission,
        OBLogLevel=SimpleNamespace(ERROR="ERROR"),
        Context=Context,
        Pipeline=pipeline,
        log=log,
    )


@pytest.fixture
def rs_sdk(monkeypatch):
    def install(devices=()):
        sdk = fake_rs(devices)
        monkeypatch.setitem(sys.modules, "pyrealsense2", sdk)
        return sdk

    return install


@pytest.fixture
def ob_sdk(monkeypatch):
    def install(devices=()):
        sdk = fake_ob(devices)
        monkeypatch.setitem(sys.modules, "pyorbbecsdk", sdk)
        return sdk

    return install


# ------------------------------------------------------------------------------------------------ --list
def test_realsense_list_prints_none_one_or_two_devices_as_text_and_json(rs_sdk):
    rs_sdk([])
    res = run("realsense", "--list")
    assert res.exit_code == 1 and res.stdout == ""
    assert res.stderr.strip() == "no realsense device found: is one connected (and its udev rules installed)?"
    res = run("realsense", "--list", "--json")
    assert res.exit_code == 1 and json.loads(res.stdout) == {"driver": "realsense", "count": 0, "devices": []}

    rs_sdk([FakeRSDevice("123456789012")])
    res = run("realsense", "--list")
    assert res.exit_code == 0, res.output
    assert res.stdout.splitlines() == [
        "serial        model                 firmware  connection",
        "123456789012  Intel RealSense D435  5.16.0.1  USB 3.2     product_line=D400",
    ]
    two = [FakeRSDevice("123456789012"), FakeRSDevice("987654321098", "Intel RealSense D455", "5.15.1", usb=None)]
    rs_sdk(two)
    res = run("realsense", "--list", "--json")
    assert res.exit_code == 0 and res.stderr == ""
    assert json.loads(res.stdout) == {
        "driver": "realsense",
        "count": 2,
        "devices": [
            {
                "serial": "123456789012",
                "name": "Intel RealSense D435",
                "firmware": "5.16.0.1",
                "connection": "USB 3.2",
                "product_line": "D400",
            },
            {
                "serial": "987654321098",
                "name": "Intel RealSense D455",
                "firmware": "5.15.1",
                "connection": None,  # no USB type reported (camera_info not supported)
                "product_line": "D400",
            },
        ],
    }
    assert run("realsense", "--list").stdout.splitlines()[2].split()[:4] == [
        "987654321098",
        "Intel",
        "RealSense",
        "D455",
    ]


def test_orbbec_list_prints_none_one_or_two_devices_and_a_busy_one(ob_sdk):
    sdk = ob_sdk([])
    res = run("orbbec", "--list", "--json")
    assert res.exit_code == 1 and json.loads(res.stdout)["devices"] == []
    assert "no orbbec device found" in res.stderr
    assert sdk.log["console"] == "ERROR"  # the SDK's console log turned down for a listing

    ob_sdk([FakeOBDevice("AY3A1320012")])
    res = run("orbbec", "--list")
    assert res.exit_code == 0
    assert res.stdout.splitlines() == [
        "serial       model              firmware  connection",
        "AY3A1320012  Orbbec Gemini 2 L  1.4.60    USB3.1",
    ]
    ob_sdk([FakeOBDevice("AY3A1320012"), FakeOBDevice("CP1L44P0006", "Orbbec Gemini 335", busy=True)])
    res = run("orbbec", "--list", "--json")
    assert res.exit_code == 0
    got = json.loads(res.stdout)
    assert got["count"] == 2 and got["devices"][0] == {
        "serial": "AY3A1320012",
        "name": "Orbbec Gemini 2 L",
        "firmware": "1.4.60",
        "connection": "USB3.1",
    }
    busy = got["devices"][1]  # another process holds it: listed from the device list alone
    assert busy["serial"] == "CP1L44P0006" and busy["name"] == "Orbbec Gemini 335" and busy["firmware"] is None
    assert busy["note"] == "cannot open it: uvc_open failed: Device or resource busy"
    text = run("orbbec", "--list").stdout.splitlines()
    assert text[2].startswith("CP1L44P0006  Orbbec Gemini 335  -") and text[2].endswith("Device or resource busy")


@pytest.mark.parametrize(
    "driver, module, hint",
    [
        ("realsense", "pyrealsense2", "pip install 'vbm-stack[realsense]'"),
        ("orbbec", "pyorbbecsdk", "pip install --no-deps pyorbbecsdk2==2.1.2"),
    ],
)
def test_a_missing_sdk_is_one_line_naming_what_to_install(monkeypatch, driver, module, hint):
    monkeypatch.setitem(sys.modules, module, None)  # import fails as if not installed
    line = one_line_error(run(driver, "--list"))
    assert line.endswith(hint) and module in line
    line = one_line_error(run(driver, "--list", "--json"))
    assert line.endswith(hint)
    line = one_line_error(run(driver, "--camera", "cam0", "--option", "exposure=auto"))
    assert hint in line and line.startswith("error: cam0: ")


def test_list_errors_and_flags_that_do_not_go_together():
    assert one_line_error(run("sim", "--list")) == "error: camera driver 'sim' has no device list (--list)"
    assert "is not available" in one_line_error(run("nosuch", "--list"))
    assert one_line_error(run("realsense", "--json")).startswith("error: --json goes with --list")
    assert one_line_error(run("realsense")).startswith("error: --camera NAME is needed")


def test_device_table_and_helpers():
    assert device_table([]) == "serial  model  firmware  connection"
    assert device_table([DeviceInfo("1")]).splitlines()[1] == "1       -      -         -"
    assert parse_pairs(["a=1", " b = x=y "]) == {"a": "1", "b": "x=y"}
    for bad in (["novalue"], ["=3"]):
        with pytest.raises(OptionError, match="--option must be NAME=VALUE"):
            parse_pairs(bad)
    with pytest.raises(OptionError, match="--option a is given twice"):
        parse_pairs(["a=1", "a=2"])
    long = short(RuntimeError("line one\n  line two " + "y" * 500))
    assert len(long) == 160 and long.startswith("line one line two") and long.endswith("...")
    assert short(RuntimeError()) == "RuntimeError"


# ------------------------------------------------------------------------------------------------ options
def test_realsense_options_are_typed_with_defaults_and_one_line_errors():
    assert RealSenseOptions().given() == [] and RealSenseOptions().describe() == "none"
    o = RealSenseOptions.from_pairs({"Visual-Preset": "high accuracy", "emitter": "off", "exposure": "AUTO"})
    assert (o.visual_preset, o.emitter, o.exposure, o.laser_power) == ("high_accuracy", False, "auto", None)
    for spelling in ("High Accuracy", "high_accuracy", "HIGH-ACCURACY", "  high   accuracy "):
        assert RealSenseOptions.from_pairs({"visual_preset": spelling}).visual_preset == "high_accuracy"
    assert RealSenseOptions.from_pairs({"laser_power": "150", "exposure": "8500"}).given() == [
        ("laser_power", 150.0),
        ("exposure", 8500),
    ]
    cases = {
        "foo": ("1", "unknown RealSense option 'foo'; the options: visual_preset, emitter, laser_power, exposure"),
        "visual_preset": (
            "ultra",
            "bad RealSense option visual_preset='ultra': allowed: one of Default, High Accuracy",
        ),
        "emitter": ("maybe", "bad RealSense option emitter='maybe': allowed: on or off"),
        "laser_power": ("400", "bad RealSense option laser_power='400': allowed: 0..360 mW"),
        "exposure": ("0", "bad RealSense option exposure='0': allowed: auto, or an integer 1..200000 us"),
    }
    for name, (value, msg) in cases.items():
        with pytest.raises(OptionError) as e:
            RealSenseOptions.from_pairs({name: value})
        assert str(e.value).startswith(msg) and "\n" not in str(e.value)
    for value in ("nan", "inf", "-1", "watt"):
        with pytest.raises(OptionError, match="laser_power"):
            RealSenseOptions.from_pairs({"laser_power": value})


def test_orbbec_options_are_typed_with_defaults_and_one_line_errors():
    assert OrbbecOptions().given() == []
    o = OrbbecOptions.from_pairs(
        {"laser": "on", "ldp": "off", "laser_power": "3", "exposure": "2000", "preset": "Hand"}
    )
    assert o.given() == [("preset", "Hand"), ("laser", True), ("ldp", False), ("laser_power", 3), ("exposure", 2000)]
    with pytest.raises(
        OptionError, match="^unknown Orbbec option 'emitter'; the options: depth_work_mode, preset, laser"
    ):
        OrbbecOptions.from_pairs({"emitter": "off"})
    for name, value in (
        ("laser", "half"),
        ("laser_power", "-1"),
        ("exposure", "0"),
        ("exposure", "fast"),
        ("preset", ""),
    ):
        with pytest.raises(OptionError, match=f"^bad Orbbec option {name}="):
            OrbbecOptions.from_pairs({name: value})


def test_realsense_options_reach_the_stereo_module_with_the_sdks_values(rs_sdk):
    from vbm.execution.cameras.realsense import RealSenseCamera

    dev = FakeRSDevice("123456789012")
    sdk = rs_sdk([dev])
    opts = {"visual_preset": "High Accuracy", "emitter": "off", "laser_power": "150", "exposure": "8500"}
    cam = RealSenseCamera("cam0", serial="123456789012", options=opts, warmup=0)
    assert dev.sensor.calls == [
        (Option.visual_preset, 3.0),  # rs400_visual_preset.high_accuracy
        (Option.emitter_enabled, 0.0),
        (Option.laser_power, 150.0),
        (Option.enable_auto_exposure, 0.0),  # a manual exposure turns auto exposure off first
        (Option.exposure, 8500.0),
    ]
    assert cam.applied_options == ["visual_preset=High Accuracy", "emitter=off", "laser_power=150", "exposure=8500"]
    cam.close()
    dev.sensor.calls.clear()
    RealSenseCamera("cam0", options=RealSenseOptions(emitter=True, exposure="auto"), warmup=0).close()
    assert dev.sensor.calls == [(Option.emitter_enabled, 1.0), (Option.enable_auto_exposure, 1.0)]
    dev.sensor.calls.clear()
    RealSenseCamera("cam0", warmup=0).close()  # no options: the device's own settings
    assert dev.sensor.calls == [] and sdk.log["started"] == 3


def test_realsense_options_the_device_refuses_are_one_line_errors(rs_sdk):
    from vbm.execution.cameras.realsense import RealSenseCamera

    dev = FakeRSDevice("123456789012", sensor=FakeStereoModule(refuse="exposure"))
    sdk = rs_sdk([dev])
    with pytest.raises(CameraError) as e:
        RealSenseCamera("cam0", options={"exposure": "9000"}, warmup=0)
    msg = str(e.value)
    assert msg.startswith("cam0: RealSense 123456789012: the device refuses --option exposure=9000: set_xu(ctrl=1)")
    assert "\n" not in msg and len(msg) < 260 and sdk.log["stopped"] == 1  # the pipeline stopped again
    dev.sensor.ranges[Option.laser_power] = (0, 150, 30)  # a D415's range
    with pytest.raises(
        CameraError, match=r"laser_power=300 is outside the device's laser_power range 0\.\.150, step 30$"
    ):
        RealSenseCamera("cam0", options={"laser_power": "300"}, warmup=0)
    with pytest.raises(CameraError) as e:  # a preset beyond the device's range: the presets it has are named
        RealSenseCamera("cam0", options={"visual_preset": "edge enhancement"}, warmup=0)
    assert str(e.value).endswith(
        "the device offers no visual preset Edge Enhancement; its presets: Custom, Default, Hand, High Accuracy, "
        "High Density, Medium Density"
    )
    del dev.sensor.ranges[Option.emitter_enabled]
    with pytest.raises(CameraError, match="stereo module has no emitter_enabled option"):
        RealSenseCamera("cam0", options={"emitter": "on"}, warmup=0)
    with pytest.raises(CameraError, match="device options .*emitter=on.* need a live device, not a recording"):
        RealSenseCamera("cam0", file="cam0.db3", options={"emitter": "on"})


def test_orbbec_options_reach_the_device_before_its_streams(ob_sdk):
    from vbm.execution.cameras.orbbec import OrbbecCamera

    dev = FakeOBDevice("AY3A1320012")
    sdk = ob_sdk([FakeOBDevice("OTHER"), dev])
    opts = {
        "exposure": "2000",
        "laser": "off",
        "ldp": "on",
        "laser_power": "4",
        "preset": "high accuracy",
        "depth_work_mode": "binned sparse default",
    }
    with pytest.raises(CameraError, match="this stand-in SDK streams nothing"):  # the pipeline, after the options
        OrbbecCamera("cam1", serial="AY3A1320012", options=opts)
    P = PropertyID
    assert dev.calls == [
        ("work_mode", "Binned Sparse Default"),  # the device's own names, matched in any case
        ("preset", "High Accuracy"),
        ("bool", P.OB_PROP_LASER_BOOL, False),
        ("bool", P.OB_PROP_LDP_BOOL, True),
        ("int", P.OB_PROP_LASER_POWER_LEVEL_CONTROL_INT, 4),
        ("bool", P.OB_PROP_DEPTH_AUTO_EXPOSURE_BOOL, False),  # auto exposure off before a manual exposure
        ("int", P.OB_PROP_DEPTH_EXPOSURE_INT, 2000),
    ]
    assert sdk.log["pipelines"] == 1
    dev.calls.clear()
    dev.props = {P.OB_PROP_LASER_CONTROL_INT: (0, 2, 1), P.OB_PROP_DEPTH_AUTO_EXPOSURE_BOOL: None}  # a Gemini 330
    with pytest.raises(CameraError, match="streams nothing"):
        OrbbecCamera("cam1", serial="AY3A1320012", options={"laser": "on", "exposure": "auto"})
    assert dev.calls == [("int", P.OB_PROP_LASER_CONTROL_INT, 1), ("bool", P.OB_PROP_DEPTH_AUTO_EXPOSURE_BOOL, True)]


def test_orbbec_options_the_device_refuses_are_one_line_errors(ob_sdk):
    from vbm.execution.cameras.orbbec import OrbbecCamera

    dev = FakeOBDevice("AY3A1320012")
    sdk = ob_sdk([dev])
    cases = {
        "laser_power=9": "cam1: Orbbec AY3A1320012: --option laser_power=9 is outside the device's range 1..6",
        "exposure=12345": "cam1: Orbbec AY3A1320012: the device refuses --option exposure=12345: setIntProperty: "
        "write failed, property OB_PROP_DEPTH_EXPOSURE_INT status: busy",
        "preset=Outdoor": "cam1: Orbbec AY3A1320012: the device has no preset 'Outdoor'; its presets: Default, Hand, "
        "High Accuracy, High Density, Medium Density",
        "depth_work_mode=fast": "cam1: Orbbec AY3A1320012: the device has no depth work mode 'fast'; its depth work "
        "modes: Unbinned Dense Default, Binned Sparse Default",
    }
    for pair, msg in cases.items():
        name, value = pair.split("=")
        with pytest.raises(CameraError) as e:
            OrbbecCamera("cam1", options={name: value})
        assert str(e.value) == msg
    del dev.props[PropertyID.OB_PROP_LDP_BOOL]
    with pytest.raises(CameraError, match=r"does not support --option ldp=off \(OB_PROP_LDP_BOOL\)$"):
        OrbbecCamera("cam1", options={"ldp": "off"})
    assert sdk.log["pipelines"] == 0  # refused before any stream
    with pytest.raises(CameraError, match="need a live device, not a recording"):
        OrbbecCamera("cam1", file="cam1.bag", options={"laser": "off"})


def test_cli_checks_options_before_the_device_opens_and_reports_device_refusals(rs_sdk, ob_sdk):
    rs = rs_sdk([FakeRSDevice("123456789012", sensor=FakeStereoModule(preset_max=2))])
    ob = ob_sdk([FakeOBDevice("AY3A1320012")])
    for args, msg in (
        (["realsense", "--option", "foo=1"], "unknown RealSense option 'foo'; the options: visual_preset, emitter"),
        (
            ["realsense", "--option", "exposure=abc"],
            "bad RealSense option exposure='abc': allowed: auto, or an integer",
        ),
        (["realsense", "--option", "emitter"], "--option must be NAME=VALUE, got 'emitter'"),
        (["orbbec", "--option", "laser=dim"], "bad Orbbec option laser='dim': allowed: on or off"),
        (["realsense", "--layout", "ros"], "--layout must be one of vbm, realsense2_camera, orbbec_camera, got 'ros'"),
    ):
        assert one_line_error(run(*args[:1], "--camera", "cam0", *args[1:])).startswith(f"error: {msg}")
    assert rs.log == {"contexts": 0, "started": 0, "stopped": 0} and ob.log["contexts"] == 0  # nothing opened
    line = one_line_error(run("realsense", "--camera", "cam0", "--option", "visual_preset=High Density"))
    assert line == (
        "error: cam0: RealSense 123456789012: the device offers no visual preset High Density; its presets: Custom, "
        "Default, Hand"
    )
    line = one_line_error(run("orbbec", "--camera", "cam1", "--option", "laser_power=0"))
    assert line == "error: cam1: Orbbec AY3A1320012: --option laser_power=0 is outside the device's range 1..6"


def test_help_names_every_driver_option():
    res = CliRunner().invoke(app, ["--help"], terminal_width=200)
    assert res.exit_code == 0
    for name in (*RealSenseOptions.names(), *OrbbecOptions.names(), "--list", "--json", "--layout"):
        assert name in res.stdout, name


# ------------------------------------------------------------------------------------------------ --layout
INTR = Intrinsics(32, 24, 30.0, 30.0, 15.5, 11.5)


class ToyCamera:
    """A camera process's source: a flat wall at 1.5 m, frames at once."""

    def __init__(self, name, serial=None, file=None, width=640, height=480, fps=30, options=None):
        self._id, self.k = name, 0

    @property
    def id(self):
        return self._id

    @property
    def intrinsics(self):
        return INTR

    def frames(self, n):
        for _ in range(n):
            self.k += 1
            yield RGBDFrame(
                self._id, self.k / 30.0, np.full((24, 32, 3), 90, np.uint8), np.full((24, 32), 1.5, np.float32)
            )

    def close(self):
        pass


@pytest.mark.parametrize(
    "flags, expected",
    [
        (
            ["--layout", "realsense2_camera"],
            (
                "camera/cam0/color/image_raw",
                "camera/cam0/aligned_depth_to_color/image_raw",
                "camera/cam0/color/camera_info",
            ),
        ),
        ([], ("cam0/color/image_raw", "cam0/depth/image_raw", "cam0/color/camera_info")),
    ],
)
def test_layout_puts_the_preview_on_the_layouts_keys(flags, expected):
    from vbm.common.config import ZenohSettings
    from vbm.common.rosmsg import decode_camera_info, decode_image
    from vbm.execution.zconfig import free_port, open_session

    registry.register("camera_driver", "toy-layout", ToyCamera)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    planner = open_session(ZenohSettings(endpoint=endpoint), "planner")
    got: dict[str, bytes] = {}
    lock = threading.Lock()

    def on_sample(sample):
        with lock:
            got.setdefault(str(sample.key_expr), sample.payload.to_bytes())

    sub = planner.declare_subscriber("**", on_sample)
    try:
        t0 = time.monotonic()
        res = run(
            "toy-layout", "--camera", "cam0", "--endpoint", endpoint, "--preview-hz", "20", "--duration", "1.5", *flags
        )
        assert res.exit_code == 0, res.output
        assert f"preview on {expected[0]}" in res.stderr and time.monotonic() - t0 < 6
    finally:
        sub.undeclare()
        planner.close()
        registry.unregister("camera_driver", "toy-layout")
    images = {k for k in got if "cams" not in k}  # the preview (not the liveliness token)
    assert images == set(expected), sorted(got)
    rgb, enc, _ = decode_image(got[expected[0]], "cam0")
    assert enc == "rgb8" and rgb.shape == (24, 32, 3)
    depth, enc, _ = decode_image(got[expected[1]], "cam0")
    assert enc == "32FC1" and float(depth[0, 0]) == 1.5
    assert decode_camera_info(got[expected[2]], "cam0") == INTR


def test_layout_goes_into_the_config_tree(tmp_path):
    import yaml

    res = run("realsense", "--camera", "cam0", "--layout", "realsense2_camera", "--dump-config")
    assert res.exit_code == 0
    layouts = yaml.safe_load(res.stdout)["cameras"]["layouts"]
    assert layouts["cam0"]["preset"] == "realsense2_camera"
    cfg = tmp_path / "rig.yaml"  # the file's other cameras kept; a camera name with a '.' works too
    cfg.write_text("cameras:\n  layouts:\n    cam7: orbbec_camera\n")
    res = run("realsense", "--camera", "cam.0", "--layout", "realsense2_camera", "--config", str(cfg), "--dump-config")
    assert res.exit_code == 0, res.output
    layouts = yaml.safe_load(res.stdout)["cameras"]["layouts"]
    assert layouts["cam.0"]["preset"] == "realsense2_camera" and layouts["cam7"]["preset"] == "orbbec_camera"


# ------------------------------------------------------------------------------------------------ the real SDKs
API_CHECK = """
import json, sys
out = {}
try:
    import pyrealsense2 as rs
except ImportError:
    rs = None
if rs is not None:
    out["rs"] = {
        "option": [n for n in OPTIONS if hasattr(rs.option, n)],
        "presets": {n: int(getattr(rs.rs400_visual_preset, n)) for n in PRESETS if hasattr(rs.rs400_visual_preset, n)},
        "camera_info": [n for n in INFO if hasattr(rs.camera_info, n)],
        "sensor": [m for m in ("supports", "get_option_range", "set_option", "get_option_value_description")
                   if hasattr(rs.sensor, m)],
        "range": [m for m in ("min", "max", "step") if hasattr(rs.option_range, m)],
        "device": [m for m in ("supports", "get_info", "first_depth_sensor") if hasattr(rs.device, m)],
    }
try:
    import pyorbbecsdk as ob
except ImportError:
    ob = None
if ob is not None:
    out["ob"] = {
        "props": [n for n in PROPS if hasattr(ob.OBPropertyID, n)],
        "device": [m for m in DEVICE if hasattr(ob.Device, m)],
        "info": [m for m in INFO_OB if hasattr(ob.DeviceInfo, m)],
        "list": [m for m in LIST if hasattr(ob.DeviceList, m)],
        "other": [hasattr(ob.OBPermissionType, "PERMISSION_WRITE"), hasattr(ob.OBLogLevel, "ERROR"),
                  hasattr(ob.Context, "set_logger_to_console"), hasattr(ob.DevicePresetList, "get_name_by_index"),
                  hasattr(ob.OBDepthWorkModeList, "get_depth_work_mode_by_index"), isinstance(ob.OBError, type)],
    }
print(json.dumps(out))
"""


def test_the_fakes_follow_the_installed_sdks_api():
    """Where pyrealsense2 / pyorbbecsdk are installed: every name the drivers call exists there, with the values
    the fakes above use (in a process of its own: see tests/test_orbbec.py on SDK objects in long processes)."""
    import subprocess

    from vbm.execution.cameras.realsense_options import PRESETS

    names = {
        "OPTIONS": [o.name for o in Option],
        "PRESETS": list(PRESETS),
        "INFO": [i.name for i in CameraInfo],
        "PROPS": [p.name for p in PropertyID],
        "DEVICE": [
            "get_device_info",
            "is_property_supported",
            "set_bool_property",
            "set_int_property",
            "get_int_property_range",
            "get_available_preset_list",
            "load_preset",
            "get_depth_work_mode_list",
            "set_depth_work_mode",
        ],
        "INFO_OB": ["get_serial_number", "get_name", "get_firmware_version", "get_connection_type"],
        "LIST": [
            "get_count",
            "get_device_by_index",
            "get_device_serial_number_by_index",
            "get_device_name_by_index",
            "get_device_connection_type_by_index",
        ],
    }
    code = "".join(f"{k} = {v!r}\n" for k, v in names.items()) + API_CHECK
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert res.returncode == 0, res.stderr[-2000:]
    got = json.loads(res.stdout.strip().splitlines()[-1])
    if not got:
        pytest.skip("neither pyrealsense2 nor pyorbbecsdk is installed")
    if "rs" in got:
        rs = got["rs"]
        assert rs["option"] == names["OPTIONS"] and rs["camera_info"] == names["INFO"]
        assert rs["sensor"] == ["supports", "get_option_range", "set_option", "get_option_value_description"]
        assert rs["range"] == ["min", "max", "step"] and len(rs["device"]) == 3
        assert rs["presets"] == {n: VisualPreset[n].value for n in rs["presets"]}  # the fake's values are the SDK's
        assert set(rs["presets"]) >= set(PRESETS) - {"edge_enhancement"}
    if "ob" in got:
        ob = got["ob"]
        assert ob["props"] == names["PROPS"] and ob["device"] == names["DEVICE"] and ob["info"] == names["INFO_OB"]
        assert ob["list"][:3] == names["LIST"][:3] and all(ob["other"])


@pytest.mark.parametrize("driver, module", [("realsense", "pyrealsense2"), ("orbbec", "pyorbbecsdk")])
def test_list_through_the_real_sdk_with_no_device_attached(driver, module):
    """As a user runs it, with the real SDK where installed: no device here, so exit 1, and stdout is the JSON
    alone (the Orbbec wheel's own import message goes to stderr)."""
    import importlib.util
    import subprocess

    if importlib.util.find_spec(module) is None:
        pytest.skip(f"{module} is not installed")
    cmd = [sys.executable, "-m", "vbm.execution.cameras.cli", driver, "--list", "--json"]
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=60)
    got = json.loads(res.stdout)  # nothing else on stdout
    if got["count"]:
        assert res.returncode == 0 and all(d["serial"] for d in got["devices"])  # a machine with a camera
    else:
        assert res.returncode == 1 and got == {"driver": driver, "count": 0, "devices": []}
        assert f"no {driver} device found" in res.stderr
