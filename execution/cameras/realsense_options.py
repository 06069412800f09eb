"""RealSense device controls: the driver's options (:class:`RealSenseOptions`), applying them to a device, and
the device list (``vbm-camera realsense --list``).

Written against librealsense's Python API as the 2.5x wheels of ``pyrealsense2`` bind it (read in
librealsense's ``wrappers/python`` sources, ``pyrs_options.cpp``, ``pyrs_device.cpp``, ``pyrs_types.cpp``,
``c_files.cpp``, and its examples; the enums are ``rs2_*_to_string`` names made pythonic; every name below
checked on the installed pyrealsense2 2.59.2 wheel), the names used:

* listing: ``rs.context().query_devices()`` (iterable devices), ``device.supports(info)``,
  ``device.get_info(info)`` for ``rs.camera_info.name``, ``serial_number``, ``firmware_version``,
  ``usb_type_descriptor``, ``product_line``;
* options, on the device's stereo module (``device.first_depth_sensor()``): ``sensor.supports(option)``,
  ``sensor.get_option_range(option)`` (``.min``, ``.max``, ``.step``), ``sensor.set_option(option, value)``,
  ``sensor.get_option_value_description(option, value)``; ``rs.option.visual_preset`` with the values of
  ``rs.rs400_visual_preset`` (``custom``, ``default``, ``hand``, ``high_accuracy``, ``high_density``,
  ``medium_density``, ``remove_ir_pattern``; ``edge_enhancement`` in newer wheels), ``rs.option.emitter_enabled``
  (0 off, 1 on), ``rs.option.laser_power`` (mW), ``rs.option.enable_auto_exposure`` (0 / 1) and ``rs.option.exposure``
  (the stereo module's exposure, microseconds).

librealsense raises ``RuntimeError`` when a device refuses a value; that text, shortened, ends the one-line
:class:`~vbm.common.camera.CameraError`. A preset this wheel's enum lacks, or one the device's option range does
not cover (the device's own presets are then named, ``get_option_value_description``), is refused the same way.
"""

from __future__ import annotations

from typing import Annotated, ClassVar, Literal

from pydantic import Field, field_validator

from vbm.common.camera import CameraError
from vbm.execution.cameras.controls import DeviceInfo, DeviceOptions, SDKMissing, label, norm_name, short

SDK_HINT = "pip install 'vbm-stack[realsense]'"  # the extra that installs pyrealsense2
# rs.rs400_visual_preset's member names -> the names librealsense shows (and the ones --option takes, in any case,
# with spaces, hyphens or underscores)
PRESETS = {
    "default": "Default",
    "high_accuracy": "High Accuracy",
    "high_density": "High Density",
    "medium_density": "Medium Density",
    "hand": "Hand",
    "remove_ir_pattern": "Remove IR Pattern",
    "edge_enhancement": "Edge Enhancement",
    "custom": "Custom",
}
MAX_EXPOSURE_US = (
    200_000  # the D4xx stereo modules' ranges stay below (D435: 1..165000 us); the device's is checked too
)
MAX_LASER_POWER_MW = 360.0  # the D4xx projectors' maximum (the device's own range is checked when it opens)


class RealSenseOptions(DeviceOptions):
    """The RealSense driver's device options (``--option NAME=VALUE``), applied in this order when the device
    opens (a visual preset first: it sets the other three). None: the device's own setting."""

    DRIVER: ClassVar[str] = "RealSense"

    visual_preset: str | None = Field(
        None,
        description="the stereo module's visual preset (rs.option.visual_preset)",
        json_schema_extra={"allowed": "one of " + ", ".join(PRESETS.values()) + " (any case; _ or - for spaces)"},
    )
    emitter: bool | None = Field(
        None,
        description="the IR projector (rs.option.emitter_enabled)",
        json_schema_extra={"allowed": "on or off"},
    )
    laser_power: float | None = Field(
        None,
        ge=0.0,
        le=MAX_LASER_POWER_MW,
        allow_inf_nan=False,
        description="the projector's power, mW (rs.option.laser_power)",
        json_schema_extra={"allowed": f"0..{MAX_LASER_POWER_MW:g} mW (the device's range is checked when it opens)"},
    )
    exposure: Literal["auto"] | Annotated[int, Field(ge=1, le=MAX_EXPOSURE_US)] | None = Field(
        None,
        description="the stereo module's exposure, us, or auto (rs.option.exposure / enable_auto_exposure)",
        json_schema_extra={"allowed": f"auto, or an integer 1..{MAX_EXPOSURE_US} us"},
    )

    @field_validator("visual_preset", mode="before")
    @classmethod
    def _preset(cls, v):
        if v is None:
            return v
        key = norm_name(str(v))
        if key not in PRESETS:
            raise ValueError(f"unknown visual preset {v!r}")
        return key

    @field_validator("exposure", mode="before")
    @classmethod
    def _auto(cls, v):
        return v.strip().lower() if isinstance(v, str) else v


def import_sdk():
    """``pyrealsense2``, or :class:`SDKMissing` naming the extra to install."""
    try:
        import pyrealsense2 as rs
    except ImportError:
        raise SDKMissing(f"the RealSense driver needs pyrealsense2: {SDK_HINT}") from None
    return rs


def list_devices() -> list[DeviceInfo]:
    """The attached RealSense devices (serial, model, firmware, USB type, product line), in librealsense's order.

    Raises:
        SDKMissing: pyrealsense2 is not installed.
        CameraError: librealsense cannot query the devices (one line).
    """
    rs = import_sdk()
    try:
        return [_device_info(rs, dev) for dev in rs.context().query_devices()]
    except RuntimeError as exc:
        raise CameraError(f"librealsense cannot list the devices: {short(exc)}") from None


def _device_info(rs, dev) -> DeviceInfo:
    def info(name: str) -> str | None:
        key = getattr(rs.camera_info, name, None)
        return str(dev.get_info(key)) if key is not None and dev.supports(key) else None

    usb = info("usb_type_descriptor")
    line = info("product_line")
    return DeviceInfo(
        serial=info("serial_number"),
        name=info("name"),
        firmware=info("firmware_version"),
        connection=f"USB {usb}" if usb else None,
        extra={"product_line": line} if line else {},
    )


def apply_options(rs, sensor, options: RealSenseOptions, what: str) -> list[str]:
    """Set ``options`` on the stereo module ``sensor`` (``device.first_depth_sensor()``), in the model's order.

    Args:
        rs: the pyrealsense2 module.
        sensor: the depth sensor, any object with librealsense's options interface.
        options: what to set.
        what: names the camera and device in the errors (``cam0: RealSense 123456789012``).
    Returns:
        ``name=value`` of each option set, as the user wrote it.
    Raises:
        CameraError: the device has no such option, the value is outside the device's range (the range or the
            presets it offers named), or the device refuses it (librealsense's text, shortened); one line.
    """
    done = []
    for name, value in options.given():
        shown = f"{name}={PRESETS[value] if name == 'visual_preset' else label(value)}"
        if name == "visual_preset":
            _set_preset(rs, sensor, value, shown, what)
        elif name == "emitter":
            _set(rs, sensor, "emitter_enabled", 1.0 if value else 0.0, shown, what)
        elif name == "laser_power":
            _set(rs, sensor, "laser_power", float(value), shown, what)
        elif value == "auto":
            _set(rs, sensor, "enable_auto_exposure", 1.0, shown, what)
        else:  # a manual exposure: auto exposure off first, or the device ignores the value
            _set(rs, sensor, "enable_auto_exposure", 0.0, shown, what)
            _set(rs, sensor, "exposure", float(value), shown, what)
        done.append(shown)
    return done


def _option(rs, sensor, option: str, shown: str, what: str):
    opt = getattr(rs.option, option, None)
    if opt is None or not sensor.supports(opt):
        raise CameraError(f"{what}: the device's stereo module has no {option} option (--option {shown})")
    return opt


def _range(sensor, opt, shown: str, what: str):
    try:
        return sensor.get_option_range(opt)
    except (RuntimeError, ValueError, TypeError) as exc:
        raise CameraError(f"{what}: the device refuses --option {shown}: {short(exc)}") from None


def _set(rs, sensor, option: str, value: float, shown: str, what: str) -> None:
    opt = _option(rs, sensor, option, shown, what)
    r = _range(sensor, opt, shown, what)
    if not float(r.min) <= value <= float(r.max):
        step = f", step {float(r.step):g}" if float(r.step) > 0 else ""
        raise CameraError(
            f"{what}: --option {shown} is outside the device's {option} range {float(r.min):g}..{float(r.max):g}{step}"
        )
    try:
        sensor.set_option(opt, value)
    except (RuntimeError, ValueError, TypeError) as exc:
        raise CameraError(f"{what}: the device refuses --option {shown}: {short(exc)}") from None


def _set_preset(rs, sensor, preset: str, shown: str, what: str) -> None:
    opt = _option(rs, sensor, "visual_preset", shown, what)
    member = getattr(rs.rs400_visual_preset, preset, None)
    if member is None:
        raise CameraError(f"{what}: this pyrealsense2 has no visual preset {PRESETS[preset]} (--option {shown})")
    r = _range(sensor, opt, shown, what)
    code = int(member)
    if not float(r.min) <= code <= float(r.max):
        offered = []
        for v in range(int(r.min), int(r.max) + 1):
            try:
                offered.append(str(sensor.get_option_value_description(opt, float(v))))
            except (RuntimeError, ValueError, TypeError):
                continue
        raise CameraError(
            f"{what}: the device offers no visual preset {PRESETS[preset]}; its presets: {', '.join(offered) or 'none'}"
        )
    try:
        sensor.set_option(opt, float(code))
    except (RuntimeError, ValueError, TypeError) as exc:
        raise CameraError(f"{what}: the device refuses --option {shown}: {short(exc)}") from None
