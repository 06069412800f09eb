"""Device controls shared by the camera drivers: typed driver options, device lists, the SDKs' errors in one line.

A driver (a ``camera_driver`` factory of :mod:`vbm.common.registry`, e.g.
:class:`~vbm.execution.cameras.realsense.RealSenseCamera`) takes part through two class attributes, which
``vbm-camera DRIVER`` looks up on the registered factory (it never names a driver's module):

* ``options_model``: a :class:`DeviceOptions` subclass kept beside the driver
  (:class:`~vbm.execution.cameras.realsense_options.RealSenseOptions`,
  :class:`~vbm.execution.cameras.orbbec_options.OrbbecOptions`). ``--option NAME=VALUE`` pairs are checked
  against it before the device is opened (:meth:`DeviceOptions.from_pairs`), and the instance is passed to
  the driver as ``options=``; the driver applies them to the device it opened, and a value the device
  refuses is a one-line :class:`~vbm.common.camera.CameraError`.
* ``list_devices()``: the attached devices as :class:`DeviceInfo` (``vbm-camera DRIVER --list``); it raises
  :class:`SDKMissing` when the driver's SDK is not installed.

A driver without ``options_model`` gets the pairs as a plain ``{name: value}`` dict (the simulated camera's
``seed`` ...).
"""

from __future__ import annotations

import os
import sys
from collections.abc import Iterable, Iterator, Mapping
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field
from typing import ClassVar

from pydantic import BaseModel, ConfigDict, ValidationError

from vbm.common.camera import CameraError

SDK_TEXT_LIMIT = 160  # characters of an SDK's exception text kept in a one-line error


class OptionError(ValueError):
    """A ``--option NAME=VALUE`` that is malformed, unknown to the driver, or out of its allowed values; one line
    naming the option and what is allowed."""


class SDKMissing(CameraError):
    """A driver's SDK is not installed; the message names the pip package (or extra) to install."""


def short(exc: BaseException, limit: int = SDK_TEXT_LIMIT) -> str:
    """An SDK's exception text as one line of at most ``limit`` characters (whitespace collapsed, cut with
    ``...``); the exception's class name when it has no text."""
    text = " ".join(str(exc).split())
    if not text:
        return exc.__class__.__name__
    return text if len(text) <= limit else text[: limit - 3].rstrip() + "..."


@contextmanager
def stdout_to_stderr() -> Iterator[None]:
    """Inside: what native code writes to file descriptor 1 goes to 2 (an SDK's messages on import or device
    queries), so a command's stdout (``--list --json``) carries only its own output. C stdio is flushed before
    the descriptor is put back. Does nothing where stdout has no file descriptor."""
    try:
        sys.stdout.flush()
        saved = os.dup(1)
    except (OSError, ValueError, AttributeError):
        yield
        return
    try:
        os.dup2(2, 1)
        yield
    finally:
        _flush_c_stdio()
        os.dup2(saved, 1)
        os.close(saved)


def _flush_c_stdio() -> None:
    try:
        import ctypes

        ctypes.CDLL(None).fflush(None)
    except (OSError, AttributeError, TypeError):
        pass


def parse_pairs(items: Iterable[str] | None) -> dict[str, str]:
    """``["emitter=off", "exposure = 8000"]`` -> ``{"emitter": "off", "exposure": "8000"}`` (stripped).

    Raises:
        OptionError: an item without ``=`` or without a name, or a name given twice.
    """
    out: dict[str, str] = {}
    for item in items or []:
        key, sep, value = str(item).partition("=")
        key = key.strip()
        if not sep or not key:
            raise OptionError(f"--option must be NAME=VALUE, got {item!r}")
        if key in out:
            raise OptionError(f"--option {key} is given twice ({key}={out[key]!r}, {key}={value.strip()!r})")
        out[key] = value.strip()
    return out


def option_key(name: str) -> str:
    """An option's name as the models spell it: ``Visual-Preset`` -> ``visual_preset``."""
    return str(name).strip().lower().replace("-", "_")


def norm_name(value: str) -> str:
    """A choice's name for matching: ``High Accuracy``, ``high-accuracy``, ``HIGH_ACCURACY`` -> ``high_accuracy``."""
    return "_".join(str(value).strip().lower().replace("-", " ").replace("_", " ").split())


class DeviceOptions(BaseModel):
    """A driver's device options (see module doc): every field optional (None: leave the device's own
    setting), typed and range-checked; fields are declared in the order the driver applies them. Each field's
    ``json_schema_extra["allowed"]`` says what it takes, for the one-line errors and ``--help``."""

    model_config = ConfigDict(frozen=True, extra="forbid")
    DRIVER: ClassVar[str] = "camera"  # named in the errors: "unknown RealSense option ..."

    @classmethod
    def names(cls) -> list[str]:
        return list(cls.model_fields)

    @classmethod
    def allowed(cls, name: str) -> str:
        extra = cls.model_fields[name].json_schema_extra or {}
        return str(extra.get("allowed", cls.model_fields[name].description or ""))

    @classmethod
    def help_text(cls) -> str:
        """One line per option: ``name: what it takes``."""
        return "\n".join(f"{n}: {cls.allowed(n)}" for n in cls.names())

    @classmethod
    def from_pairs(cls, pairs: Mapping[str, object]):
        """The options from ``--option`` pairs (values as given: strings from the command line, or typed).

        Raises:
            OptionError: an unknown name (the allowed names listed) or a bad value (the option's allowed values
                or range), one line.
        """
        values: dict[str, object] = {}
        for raw, value in pairs.items():
            key = option_key(raw)
            if key not in cls.model_fields:
                raise OptionError(f"unknown {cls.DRIVER} option {str(raw)!r}; the options: {', '.join(cls.names())}")
            values[key] = value
        try:
            return cls(**values)
        except ValidationError as exc:
            name = str(exc.errors()[0]["loc"][0])
            raise OptionError(
                f"bad {cls.DRIVER} option {name}={values.get(name)!r}: allowed: {cls.allowed(name)}"
            ) from None

    @classmethod
    def coerce(cls, options):
        """``options`` as this model: None -> no options, a mapping -> :meth:`from_pairs`, an instance as is."""
        if options is None:
            return cls()
        if isinstance(options, cls):
            return options
        if isinstance(options, Mapping):
            return cls.from_pairs(options)
        raise OptionError(f"{cls.DRIVER} options must be {cls.__name__} or a mapping, got {type(options).__name__}")

    def given(self) -> list[tuple[str, object]]:
        """(name, value) of the options set, in the order they are applied (the fields' order)."""
        return [(n, getattr(self, n)) for n in type(self).model_fields if getattr(self, n) is not None]

    def describe(self) -> str:
        """``visual_preset=high_accuracy, emitter=off``; ``none`` when nothing is set."""
        return ", ".join(f"{n}={label(v)}" for n, v in self.given()) or "none"


def label(value: object) -> str:
    """An option value as the user writes it: ``True`` -> ``on``, ``8000`` -> ``8000``."""
    if isinstance(value, bool):
        return "on" if value else "off"
    if isinstance(value, float) and value.is_integer():
        return str(int(value))
    return str(value)


@dataclass(frozen=True)
class DeviceInfo:
    """One attached device, as ``--list`` prints it. ``None``: the SDK does not report that field.

    Attributes:
        serial: the serial number (what ``--serial`` takes).
        name: the model name (``Intel RealSense D435``, ``Orbbec Gemini 2 L``).
        firmware: the firmware version.
        connection: how it is attached (``USB 3.2``, ``USB3.1``, ``Ethernet``).
        extra: other fields the SDK reports (``product_line``, ``note`` ...).
    """

    serial: str | None
    name: str | None = None
    firmware: str | None = None
    connection: str | None = None
    extra: dict[str, str] = field(default_factory=dict)

    def as_dict(self) -> dict:
        d = asdict(self)
        d.update(d.pop("extra"))
        return d


LIST_COLUMNS = (("serial", "serial"), ("name", "model"), ("firmware", "firmware"), ("connection", "connection"))


def device_table(devices: list[DeviceInfo]) -> str:
    """The devices as an aligned text table (one header line, one line per device; ``-`` for unknown fields;
    extra fields appended as ``key=value``)."""
    rows = [[h for _, h in LIST_COLUMNS]]
    for d in devices:
        cells = [getattr(d, attr) or "-" for attr, _ in LIST_COLUMNS]
        cells.append(" ".join(f"{k}={v}" for k, v in d.extra.items() if v is not None))
        rows.append(cells)
    widths = [max(len(r[i]) for r in rows) for i in range(len(LIST_COLUMNS))]
    lines = []
    for r in rows:
        line = "  ".join(c.ljust(w) for c, w in zip(r[: len(widths)], widths, strict=True))
        if len(r) > len(widths) and r[-1]:
            line += "  " + r[-1]
        lines.append(line.rstrip())
    return "\n".join(lines)
