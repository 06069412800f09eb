"""The robot description: the one typed home of every number the stack knows about its mobile manipulator.

A description is a YAML file (the shipped ones in ``robots/``, installed as ``vbm.robots``) read into
:class:`RobotDescription`: the base (footprint, self box, margins, the simulator's URDF), the arm (URDF, mount,
base and end-effector links, joints, limits, rest pose, grasp tool offset), the grasp (approach, IK tolerances),
the inverse reachability map's grid and the look the simulator renders (colours per link, the top view the
planner stamps into maps). Files a description names (URDFs, ``robot_top.npz``, ``irm_h*.npz``) are relative to
its data folder: ``robots/NAME/`` beside ``robots/NAME.yaml``; ``pybullet_data:PATH`` names a file pybullet's
data package ships.

Base frame: origin on the floor under the base centre, x forward, y left, z up; metres. A rectangle is
``(cx, cy, hx, hy)``: centre and half sizes in the base frame, axis-aligned with it.

The active description (:func:`active_robot`) is the one the process plans for: the config tree's
``robot.description`` (a shipped name or a YAML path) as a command reads it (:func:`use_robot`); the preset
``husky_panda`` when nothing chose another. Bad descriptions are one-line :class:`RobotDescriptionError` messages
naming the field (``base.footprint``, ``arm.ee_link``, ...).
"""

from __future__ import annotations

import hashlib
import importlib.util
import json
import math
import re
import xml.etree.ElementTree as ET
from functools import lru_cache
from pathlib import Path
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

ROBOTS_DIR = Path(__file__).resolve().parent.parent / "robots"  # vbm.robots: the shipped descriptions
DEFAULT_ROBOT = "husky_panda"
PYBULLET_DATA = "pybullet_data:"

Rect = tuple[float, float, float, float]
RGB = tuple[int, int, int]


class RobotDescriptionError(ValueError):
    """A robot description is unreadable or invalid; the message is one line and names the field."""


class _Part(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")


def _check_rect(r: Rect, field: str) -> None:
    if not all(math.isfinite(v) for v in r):
        raise ValueError(f"{field}: {r} must be 4 finite numbers (cx, cy, hx, hy)")
    if r[2] <= 0 or r[3] <= 0:
        raise ValueError(f"{field}: half sizes hx, hy must be > 0 (got {r[2]}, {r[3]})")


class BaseSpec(_Part):
    """The mobile base as the planner sees it from above (base frame, metres)."""

    urdf: str = Field(description="the simulator's model of the base: a file in the data folder or pybullet_data:PATH")
    footprint: tuple[Rect, ...] = Field(min_length=1, description="union of base-frame rectangles (cx, cy, hx, hy)")
    inscribed_radius: float = Field(gt=0, description="radius of the navigation costmap's inflation, m")
    self_box: Rect = Field(description="the robot's box in the ortho map (base, arm at rest), with a margin")
    self_margin: float = Field(0.15, ge=0, description="margin of the costmap's own cells, m")
    check_pad: float = Field(0.015, ge=0, description="the planner's footprint check grows the base by this, m")
    start_clearance: float = Field(0.05, ge=0, description="simulated start poses keep this far from every box, m")

    @model_validator(mode="after")
    def _sizes(self) -> BaseSpec:
        for i, r in enumerate(self.footprint):
            _check_rect(r, f"footprint[{i}]")
        _check_rect(self.self_box, "self_box")
        return self


class ArmSpec(_Part):
    """The arm: its URDF, where it sits on the base, and its joints."""

    urdf: str = Field(description="the arm's URDF: a file in the data folder or pybullet_data:PATH")
    mount: tuple[float, float, float] = Field(description="the arm's base link origin in the base frame, m")
    base_link: str = Field(description="the URDF's root link (placed at mount)")
    ee_link: str = Field(description="the link the grasp IK moves to the grasp point")
    joints: tuple[str, ...] = Field(min_length=1, description="the arm's joints in IK order")
    lower: tuple[float, ...] | None = Field(None, description="joint lower limits, rad (None: the URDF's)")
    upper: tuple[float, ...] | None = Field(None, description="joint upper limits, rad (None: the URDF's)")
    rest: tuple[float, ...] = Field(description="rest configuration (IK start, the pose the maps show), rad")
    finger_joints: tuple[str, ...] = Field((), description="gripper joints, held open")
    finger_open: float = Field(0.0, ge=0, description="the fingers' open position (their IK range is 0..this)")
    tcp_offset: float = Field(0.0, ge=0, description="grasp point ahead of ee_link along its z axis, m")
    rest_part: Rect = Field(description="top view of the arm at rest (cx, cy, hx, hy), base frame")
    max_reach: float = Field(gt=0, description="no grasp farther than this from the mount (x, y) is solved, m")

    @model_validator(mode="after")
    def _joints(self) -> ArmSpec:
        n = len(self.joints)
        for name in ("lower", "upper", "rest"):
            if getattr(self, name) is not None and len(getattr(self, name)) != n:
                raise ValueError(f"{name}: {len(getattr(self, name))} values for {n} joints")
        if self.lower is not None and self.upper is not None:
            for j, lo, hi, q in zip(self.joints, self.lower, self.upper, self.rest, strict=True):
                if not lo <= q <= hi:
                    raise ValueError(f"rest: joint {j} at {q} lies outside its limits [{lo}, {hi}]")
        _check_rect(self.rest_part, "rest_part")
        if self.mount[2] < 0:
            raise ValueError(f"mount: height {self.mount[2]} m is below the floor")
        return self


class GraspSpec(_Part):
    """The grasp and the IK that checks it."""

    approach: Literal["top_down"] = Field("top_down", description="top_down: gripper z down at the cube centre")
    ik_pos_tol: float = Field(0.01, gt=0, description="a solution is within this of the grasp point, m")
    ik_orn_tol: float = Field(0.10, gt=0, description="and within this of the hand's orientation, rad")
    ik_refine: int = Field(6, ge=1, description="repeated IK calls from the previous solution")
    ik_iterations: int = Field(60, ge=1, description="pybullet IK iterations per call")


class IRMSpec(_Part):
    """The base-frame grid the inverse reachability map is solved on."""

    extent: tuple[float, float, float, float] = Field(description="x0, x1, y0, y1 in the base frame, m")
    res: float = Field(0.01, gt=0, description="grid step, m")
    erode: int = Field(2, ge=0, description="cells taken off the solved region's border (safety margin)")

    @model_validator(mode="after")
    def _extent(self) -> IRMSpec:
        x0, x1, y0, y1 = self.extent
        if not (x0 < x1 and y0 < y1):
            raise ValueError(f"extent: {self.extent} needs x0 < x1 and y0 < y1")
        return self


class LookSpec(_Part):
    """How the simulator colours the robot (its analytic ortho map) and the top view the planner stamps."""

    base_colour: RGB
    base_links: tuple[str, ...] = Field(description="base links drawn in base_colour (the URDF root included)")
    wheel_colour: RGB = (40, 40, 40)
    wheel_links: tuple[str, ...] = ()
    arm_colour: RGB = (235, 235, 235)
    top_view: str = Field("robot_top.npz", description="the robot from above (python -m vbm.sim.world.robot_template)")

    @model_validator(mode="after")
    def _colours(self) -> LookSpec:
        for name in ("base_colour", "wheel_colour", "arm_colour"):
            if not all(0 <= c <= 255 for c in getattr(self, name)):
                raise ValueError(f"{name}: {getattr(self, name)} must be 3 integers 0..255")
        return self


class ModelsSpec(_Part):
    """The robot's own trained models, in its data folder (None: the shipped ones in ``policy/models``, which were
    trained for the preset). Not part of the robot's identity (:attr:`RobotDescription.hash`)."""

    stage1: str | None = Field(None, description="stage-1 checkpoint (its ONNX exports beside it)")
    stage2: str | None = Field(None, description="stage-2 GNN checkpoint")


class RobotDescription(_Part):
    """A mobile manipulator (see module doc). ``source``: the YAML it was read from (not part of its identity)."""

    name: str = Field(pattern=r"^[A-Za-z0-9_\-]+$")
    base: BaseSpec
    arm: ArmSpec
    grasp: GraspSpec = GraspSpec()
    irm: IRMSpec
    look: LookSpec
    models: ModelsSpec = ModelsSpec()
    source: str = Field("", exclude=True)

    @model_validator(mode="after")
    def _mount_on_base(self) -> RobotDescription:
        x, y = self.arm.mount[:2]
        if not any(abs(x - cx) <= hx and abs(y - cy) <= hy for cx, cy, hx, hy in self.base.footprint):
            raise ValueError(f"arm.mount: ({x}, {y}) lies outside the base footprint (base.footprint)")
        if self.base.inscribed_radius > self.circumscribed_radius:
            raise ValueError(
                f"base.inscribed_radius: {self.base.inscribed_radius} m exceeds the footprint's circumscribed "
                f"radius {self.circumscribed_radius:.3f} m"
            )
        return self

    @property
    def circumscribed_radius(self) -> float:
        """Farthest footprint corner from the base centre, m."""
        return max(math.hypot(abs(cx) + hx, abs(cy) + hy) for cx, cy, hx, hy in self.base.footprint)

    @property
    def reach_radius(self) -> float:
        """Farthest point of the footprint or the arm at rest from the base centre, m."""
        parts = (*self.base.footprint, self.arm.rest_part)
        return max(math.hypot(abs(cx) + hx, abs(cy) + hy) for cx, cy, hx, hy in parts)

    @property
    def data_dir(self) -> Path:
        """The folder of its files: ``NAME/`` beside the YAML (``robots/NAME/`` for a shipped one)."""
        src = Path(self.source) if self.source else ROBOTS_DIR / f"{self.name}.yaml"
        return src.parent / src.stem

    def file(self, ref: str) -> Path:
        """A file the description names (``pybullet_data:PATH`` or relative to :attr:`data_dir`)."""
        if ref.startswith(PYBULLET_DATA):
            return pybullet_data_dir() / ref[len(PYBULLET_DATA) :]
        return self.data_dir / ref

    def fields(self) -> dict:
        """Its fields as plain JSON types (what a checkpoint stores): the robot, without its models."""
        return self.model_dump(mode="json", exclude={"models"})

    def model_file(self, stage: str) -> Path | None:
        """The robot's own checkpoint of ``stage`` ("stage1" or "stage2"), or None (the shipped one)."""
        ref = getattr(self.models, stage)
        return None if ref is None else self.file(ref)

    @property
    def hash(self) -> str:
        """Canonical hash of :meth:`fields` (sorted keys, compact JSON, sha256, 16 hex digits)."""
        return fields_hash(self.fields())

    @property
    def spec(self) -> str:
        """What :func:`load_description` reads it back from in another process: a shipped robot's name (so a
        worker on another machine finds its own copy), else its YAML path."""
        if self.source and Path(self.source).resolve() == (ROBOTS_DIR / f"{Path(self.source).stem}.yaml").resolve():
            return Path(self.source).stem
        return self.source or self.name

    @property
    def label(self) -> str:
        return f"{self.name} ({self.hash})"


def fields_hash(fields: dict) -> str:
    """The canonical hash of a description's fields (as :meth:`RobotDescription.fields` gives them)."""
    text = json.dumps(fields, sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def pybullet_data_dir() -> Path:
    """pybullet's data package's folder (found, not imported: the core runs without pybullet)."""
    spec = importlib.util.find_spec("pybullet_data")
    if spec is None or not spec.submodule_search_locations:
        raise RobotDescriptionError("pybullet_data: not installed (pip install pybullet) to resolve pybullet_data:")
    return Path(list(spec.submodule_search_locations)[0])


def urdf_limits(path: Path, joints: tuple[str, ...]) -> tuple[tuple[float, ...], tuple[float, ...]]:
    """(lower, upper) limits (rad) of the named joints from a URDF's ``<limit>`` elements.

    Raises:
        RobotDescriptionError: a joint without limits (continuous, or none given).
    """
    root = ET.parse(path).getroot()
    found = {e.get("name"): e.find("limit") for e in root.iter("joint")}
    lower, upper = [], []
    for j in joints:
        lim = found.get(j)
        if lim is None or lim.get("lower") is None or lim.get("upper") is None:
            raise RobotDescriptionError(
                f"arm.lower: joint {j!r} has no limits in {path.name}; give arm.lower, arm.upper"
            )
        lower.append(float(lim.get("lower")))
        upper.append(float(lim.get("upper")))
    return tuple(lower), tuple(upper)


def _with_urdf_limits(desc: RobotDescription) -> RobotDescription:
    """The description with ``arm.lower`` / ``arm.upper`` read from the arm's URDF where it does not give them."""
    arm = desc.arm
    if arm.lower is not None and arm.upper is not None:
        return desc
    path = desc.file(arm.urdf)
    if not path.exists():
        raise RobotDescriptionError(
            f"{_where(desc)}arm.lower: not given, and the URDF {path} to read it from is missing"
        )
    lower, upper = urdf_limits(path, arm.joints)
    values = desc.model_dump(mode="json")
    values["arm"].update(lower=arm.lower or lower, upper=arm.upper or upper)
    return parse_description(values, source=desc.source)


def urdf_names(path: Path) -> tuple[set[str], set[str]]:
    """(link names, joint names) of a URDF file (XML, no simulator)."""
    try:
        root = ET.parse(path).getroot()
    except (OSError, ET.ParseError) as exc:
        raise RobotDescriptionError(f"{path}: not a readable URDF ({exc})") from None
    return {e.get("name") for e in root.iter("link")}, {e.get("name") for e in root.iter("joint")}


def check_urdfs(desc: RobotDescription) -> None:
    """Every link and joint the description names is in its URDFs (skipped for pybullet_data files where that
    package is not installed: the simulator checks them when it loads them).

    Raises:
        RobotDescriptionError: the field and the missing name.
    """
    a, look = desc.arm, desc.look
    names = {  # URDF field -> [(field, "link" | "joint", names the field gives)]
        "base.urdf": [("look.base_links", "link", look.base_links), ("look.wheel_links", "link", look.wheel_links)],
        "arm.urdf": [
            ("arm.base_link", "link", (a.base_link,)),
            ("arm.ee_link", "link", (a.ee_link,)),
            ("arm.joints", "joint", a.joints),
            ("arm.finger_joints", "joint", a.finger_joints),
        ],
    }
    for urdf_field, ref in (("base.urdf", desc.base.urdf), ("arm.urdf", a.urdf)):
        if ref.startswith(PYBULLET_DATA) and importlib.util.find_spec("pybullet_data") is None:
            continue
        path = desc.file(ref)
        if not path.exists():
            raise RobotDescriptionError(f"{_where(desc)}{urdf_field}: {ref} not found ({path})")
        have = dict(zip(("link", "joint"), urdf_names(path), strict=True))
        for field, kind, wanted in names[urdf_field]:
            missing = [n for n in wanted if n not in have[kind]]
            if missing:
                raise RobotDescriptionError(
                    f"{_where(desc)}{field}: {missing[0]!r} is not a {kind} of {path.name} "
                    f"({kind}s: {', '.join(sorted(have[kind]))})"
                )


def _where(desc: RobotDescription) -> str:
    return f"{desc.source}: " if desc.source else ""


def robot_path(spec: str | Path) -> Path:
    """A shipped description's name (``husky_panda``) or a YAML path -> the YAML path."""
    s = str(spec)
    if s.endswith((".yaml", ".yml")) or "/" in s or "\\" in s:
        return Path(s)
    return ROBOTS_DIR / f"{s}.yaml"


def shipped_robots() -> list[str]:
    """Names of the descriptions in ``robots/``."""
    return sorted(p.stem for p in ROBOTS_DIR.glob("*.yaml"))


def parse_description(values: dict, source: str = "") -> RobotDescription:
    """A description from a mapping; one-line :class:`RobotDescriptionError` naming the field."""
    try:
        desc = RobotDescription(**values, source=source)
    except ValidationError as exc:
        err = exc.errors()[0]
        loc = ".".join(str(x) for x in err["loc"])
        msg = err["msg"].removeprefix("Value error, ")
        head, sep, rest = msg.partition(": ")
        if loc and sep and re.fullmatch(r"[A-Za-z_][\w\[\]]*", head):  # a section's check names its field
            loc, msg = f"{loc}.{head}", rest
        where = f"{source}: " if source else ""
        raise RobotDescriptionError(f"{where}{loc + ': ' if loc else ''}{msg}") from None
    except TypeError as exc:
        raise RobotDescriptionError(f"{source}: {exc}") from None
    check_urdfs(desc)
    return _with_urdf_limits(desc)


@lru_cache(maxsize=32)
def _load(path: str, mtime: float) -> RobotDescription:
    import yaml

    try:
        values = yaml.safe_load(Path(path).read_text())
    except (OSError, yaml.YAMLError) as exc:
        raise RobotDescriptionError(f"{path}: cannot read the robot description ({type(exc).__name__})") from None
    if not isinstance(values, dict):
        raise RobotDescriptionError(f"{path}: a robot description is a mapping (name, base, arm, grasp, irm, look)")
    return parse_description(values, source=path)


def load_description(spec: str | Path = DEFAULT_ROBOT) -> RobotDescription:
    """Read a description: a shipped name (``husky_panda``, see :func:`shipped_robots`) or a YAML path.

    Raises:
        RobotDescriptionError: no such file, or an invalid description (one line naming the field).
    """
    path = robot_path(spec)
    if not path.exists():
        raise RobotDescriptionError(f"robot description {spec!s}: no such file {path} (shipped: {shipped_robots()})")
    path = path.resolve()
    return _load(str(path), path.stat().st_mtime)


_ACTIVE: list[RobotDescription] = []


def active_robot() -> RobotDescription:
    """The description this process plans for (:func:`use_robot`; the preset until something chose another)."""
    if not _ACTIVE:
        _ACTIVE.append(load_description(DEFAULT_ROBOT))
    return _ACTIVE[0]


def use_robot(spec: RobotDescription | str | Path) -> RobotDescription:
    """Make ``spec`` (a description, a shipped name or a YAML path) the active description; returns it."""
    desc = spec if isinstance(spec, RobotDescription) else load_description(spec)
    _ACTIVE[:] = [desc]
    return desc
