"""Orbbec device controls: the driver's options (:class:`OrbbecOptions`), applying them to a device, and the
device list (``vbm-camera orbbec --list``).

Written against the Python API of the Orbbec SDK v2 binding ``pyorbbecsdk`` as its v2 sources bind it (read in
orbbec/pyorbbecsdk, branch v2-main, tags v2.0.10 / v2.0.11: ``src/pyorbbecsdk/device.cpp``, ``context.cpp``,
``properties.cpp``, ``types.cpp``, the SDK's ``libobsensor/h/Property.h`` and the examples ``enumerate.py``,
``preset.py``, ``depth_work_mode.py``; every name below checked on the installed ``pyorbbecsdk2`` 2.1.2 wheel).
The names used:

* listing: ``Context().query_devices()`` -> ``DeviceList`` (``get_count()``, ``get_device_by_index(i)``,
  ``get_device_serial_number_by_index(i)``; ``get_device_name_by_index(i)`` and
  ``get_device_connection_type_by_index(i)`` where the wheel has them, 2.1); ``device.get_device_info()`` ->
  ``DeviceInfo`` (``get_name()``, ``get_serial_number()``, ``get_firmware_version()``, ``get_connection_type()``);
  ``Context.set_logger_to_console(OBLogLevel.ERROR)`` keeps the SDK's log lines off a listing, and the wheel's
  own import message ("load extensions from ...", written to stdout) is sent to stderr so ``--json`` stays clean;
* properties: ``device.is_property_supported(OBPropertyID.X, OBPermissionType.PERMISSION_WRITE)``,
  ``set_bool_property``, ``set_int_property``, ``get_int_property_range`` (``.min``, ``.max``, ``.step``) with
  ``OB_PROP_LASER_BOOL`` (on / off; else ``OB_PROP_LASER_CONTROL_INT`` 0 off / 1 on, as the Gemini 330 series
  has it), ``OB_PROP_LDP_BOOL`` (laser distance protection), ``OB_PROP_LASER_POWER_LEVEL_CONTROL_INT`` (the
  projector's power level; ``OB_PROP_LASER_ENERGY_LEVEL_INT`` is its old name), ``OB_PROP_DEPTH_AUTO_EXPOSURE_BOOL``
  and ``OB_PROP_DEPTH_EXPOSURE_INT`` (the depth camera's exposure, in the device's units);
* depth presets: ``device.get_available_preset_list()`` (``get_count()``, ``get_name_by_index(i)``),
  ``device.load_preset(name)``; depth work modes: ``device.get_depth_work_mode_list()`` (``get_count()``,
  ``get_depth_work_mode_by_index(i).name``), ``device.set_depth_work_mode(name)``.

The SDK raises ``OBError`` (or ``RuntimeError``) when a device refuses a value; that text, shortened, ends the
one-line :class:`~vbm.common.camera.CameraError`.
"""

from __future__ import annotations

from typing import Annotated, ClassVar, Literal

from pydantic import Field, field_validator

from vbm.common.camera import CameraError
from vbm.execution.cameras.controls import (
    DeviceInfo,
    DeviceOptions,
    SDKMissing,
    label,
    norm_name,
    short,
    stdout_to_stderr,
)

SDK_HINT = "pip install --no-deps pyorbbecsdk2==2.1.2"  # --no-deps: see vbm.execution.cameras.orbbec


class OrbbecOptions(DeviceOptions):
    """The Orbbec driver's device options (``--option NAME=VALUE``), applied in this order before the streams
    start (a work mode and a preset first: they set the others). None: the device's own setting."""

    DRIVER: ClassVar[str] = "Orbbec"

    depth_work_mode: str | None = Field(
        None,
        min_length=1,
        description="the depth work mode by name (set_depth_work_mode)",
        json_schema_extra={"allowed": "a depth work mode of the device by name (checked when it opens)"},
    )
    preset: str | None = Field(
        None,
        min_length=1,
        description="a depth preset by name (load_preset)",
        json_schema_extra={
            "allowed": "a preset of the device by name, e.g. Default, High Accuracy, Hand (checked when it opens)"
        },
    )
    laser: bool | None = Field(
        None,
        description="the projector (OB_PROP_LASER_BOOL / OB_PROP_LASER_CONTROL_INT)",
        json_schema_extra={"allowed": "on or off"},
    )
    ldp: bool | None = Field(
        None,
        description="laser distance protection (OB_PROP_LDP_BOOL)",
        json_schema_extra={"allowed": "on or off"},
    )
    laser_power: int | None = Field(
        None,
        ge=0,
        description="the projector's power level (OB_PROP_LASER_POWER_LEVEL_CONTROL_INT)",
        json_schema_extra={"allowed": "an integer level >= 0 (the device's range is checked when it opens)"},
    )
    exposure: Literal["auto"] | Annotated[int, Field(ge=1)] | None = Field(
        None,
        description="the depth camera's exposure in device units, or auto (OB_PROP_DEPTH_EXPOSURE_INT / "
        "OB_PROP_DEPTH_AUTO_EXPOSURE_BOOL)",
        json_schema_extra={
            "allowed": "auto, or an integer >= 1 in the device's units (its range is checked when it opens)"
        },
    )

    @field_validator("depth_work_mode", "preset", mode="before")
    @classmethod
    def _strip(cls, v):
        return v.strip() if isinstance(v, str) else v

    @field_validator("exposure", mode="before")
    @classmethod
    def _auto(cls, v):
        return v.strip().lower() if isinstance(v, str) else v


def import_sdk():
    """``pyorbbecsdk``, or :class:`SDKMissing` naming the wheel to install."""
    try:
        import pyorbbecsdk as ob
    except ImportError:
        raise SDKMissing(f"the Orbbec driver needs pyorbbecsdk: {SDK_HINT}") from None
    return ob


def sdk_errors(ob) -> tuple[type[BaseException], ...]:
    return (RuntimeError, ob.OBError) if isinstance(getattr(ob, "OBError", None), type) else (RuntimeError,)


def list_devices() -> list[DeviceInfo]:
    """The attached Orbbec devices (serial, model, firmware, connection), in the SDK's order. A device that
    cannot be opened (another process holds it) is listed by its serial, with a note.

    Raises:
        SDKMissing: pyorbbecsdk is not installed.
        CameraError: the SDK cannot query the devices (one line).
    """
    with stdout_to_stderr():  # the wheel prints "load extensions from ..." on stdout when imported
        ob = import_sdk()
        errors = sdk_errors(ob)
        try:
            ob.Context.set_logger_to_console(ob.OBLogLevel.ERROR)
        except (AttributeError, *errors):
            pass
        try:
            devices = ob.Context().query_devices()
            return [_device_info(devices, i, errors) for i in range(int(devices.get_count()))]
        except errors as exc:
            raise CameraError(f"the Orbbec SDK cannot list the devices: {short(exc)}") from None


def _device_info(devices, i: int, errors) -> DeviceInfo:
    """Device ``i`` of a ``DeviceList``: from its ``DeviceInfo`` (the device opened), else from the list alone."""
    try:
        info = devices.get_device_by_index(i).get_device_info()
        return DeviceInfo(
            serial=str(info.get_serial_number()),
            name=str(info.get_name()),
            firmware=str(info.get_firmware_version()),
            connection=str(info.get_connection_type()) or None,
        )
    except errors as exc:

        def by_index(method: str) -> str | None:
            fn = getattr(devices, method, None)
            return str(fn(i)) if fn is not None else None

        return DeviceInfo(
            serial=by_index("get_device_serial_number_by_index"),
            name=by_index("get_device_name_by_index"),
            connection=by_index("get_device_connection_type_by_index"),
            extra={"note": f"cannot open it: {short(exc, 80)}"},
        )


def apply_options(ob, device, options: OrbbecOptions, what: str) -> list[str]:
    """Set ``options`` on ``device`` (an opened ``pyorbbecsdk.Device``, before its streams start), in the model's
    order.

    Args:
        ob: the pyorbbecsdk module.
        device: the device, any object with the SDK's ``Device`` interface.
        options: what to set.
        what: names the camera and device in the errors (``cam1: Orbbec AY3A1320012``).
    Returns:
        ``name=value`` of each option set, as the user wrote it.
    Raises:
        CameraError: the device does not support the option, the value is outside its range (named), a preset
            or work mode it does not have (its own listed), or it refuses the value (the SDK's text, shortened).
    """
    errors, done = sdk_errors(ob), []
    for name, value in options.given():
        shown = f"{name}={label(value)}"
        try:
            if name == "depth_work_mode":
                _pick(
                    device.get_depth_work_mode_list(), "depth work mode", value, shown, what, device.set_depth_work_mode
                )
            elif name == "preset":
                _pick(device.get_available_preset_list(), "preset", value, shown, what, device.load_preset)
            elif name == "laser":
                _set_laser(ob, device, value, shown, what)
            elif name == "ldp":
                _set_bool(ob, device, "OB_PROP_LDP_BOOL", value, shown, what)
            elif name == "laser_power":
                _set_int(ob, device, "OB_PROP_LASER_POWER_LEVEL_CONTROL_INT", value, shown, what)
            elif value == "auto":
                _set_bool(ob, device, "OB_PROP_DEPTH_AUTO_EXPOSURE_BOOL", True, shown, what)
            else:  # a manual exposure: auto exposure off first, or the device overrides the value
                _set_bool(ob, device, "OB_PROP_DEPTH_AUTO_EXPOSURE_BOOL", False, shown, what)
                _set_int(ob, device, "OB_PROP_DEPTH_EXPOSURE_INT", value, shown, what)
        except errors as exc:
            raise CameraError(f"{what}: the device refuses --option {shown}: {short(exc)}") from None
        done.append(shown)
    return done


def _supported(ob, device, prop: str) -> object | None:
    """The property's ``OBPropertyID`` when the device can write it, else None."""
    pid = getattr(ob.OBPropertyID, prop, None)
    if pid is None:
        return None
    return pid if device.is_property_supported(pid, ob.OBPermissionType.PERMISSION_WRITE) else None


def _need(ob, device, prop: str, shown: str, what: str):
    pid = _supported(ob, device, prop)
    if pid is None:
        raise CameraError(f"{what}: the device does not support --option {shown} ({prop})")
    return pid


def _set_bool(ob, device, prop: str, value: bool, shown: str, what: str) -> None:
    device.set_bool_property(_need(ob, device, prop, shown, what), bool(value))


def _set_int(ob, device, prop: str, value: int, shown: str, what: str) -> None:
    pid = _need(ob, device, prop, shown, what)
    r = device.get_int_property_range(pid)
    if not int(r.min) <= int(value) <= int(r.max):
        step = f", step {int(r.step)}" if int(r.step) > 1 else ""
        raise CameraError(f"{what}: --option {shown} is outside the device's range {int(r.min)}..{int(r.max)}{step}")
    device.set_int_property(pid, int(value))


def _set_laser(ob, device, on: bool, shown: str, what: str) -> None:
    """The laser on / off: ``OB_PROP_LASER_BOOL``, or ``OB_PROP_LASER_CONTROL_INT`` (0 / 1) where the device has
    that instead (Gemini 330 series)."""
    pid = _supported(ob, device, "OB_PROP_LASER_BOOL")
    if pid is not None:
        device.set_bool_property(pid, bool(on))
        return
    pid = _supported(ob, device, "OB_PROP_LASER_CONTROL_INT")
    if pid is None:
        raise CameraError(
            f"{what}: the device does not support --option {shown} (OB_PROP_LASER_BOOL, OB_PROP_LASER_CONTROL_INT)"
        )
    device.set_int_property(pid, 1 if on else 0)


def _pick(choices, kind: str, wanted: str, shown: str, what: str, apply) -> None:
    """Apply the device's own name of ``wanted`` (matched in any case, ``_`` / ``-`` for spaces) among ``choices``
    (a preset list or a depth work mode list)."""
    count = int(choices.get_count()) if choices is not None else 0
    if hasattr(choices, "get_name_by_index"):
        names = [str(choices.get_name_by_index(i)) for i in range(count)]
    else:
        names = [str(choices.get_depth_work_mode_by_index(i).name) for i in range(count)]
    if not names:
        raise CameraError(f"{what}: the device has no {kind}s (--option {shown})")
    match = [n for n in names if norm_name(n) == norm_name(wanted)]
    if not match:
        raise CameraError(f"{what}: the device has no {kind} {wanted!r}; its {kind}s: {', '.join(names)}")
    apply(match[0])
