"""The collection plan: one task, its instruction, the scenes and how many demos each (FP3: 8 x 10), from TOML.

FP3's post-training recipe favours diversity over quantity: 10 teleoperated demos in each of 8 environments
with 8 different objects. A plan says which::

    task = "pick_ball"                       # an id, recorded with every episode
    instruction = "pick up the ball"         # the language instruction (DROID's current_task)
    demos_per_scene = 10                     # successful demos wanted per scene
    max_seconds = 60.0                       # a demo longer than this ends as a failure
    building = "lab"                         # optional, DROID's attribute

    [[scenes]]
    scene_id = "kitchen_counter"
    object_id = "red_mug"
    setup = "mug upright, 20 cm left of the sink"   # optional, shown to the operator

      [scenes.twin]                          # optional: how the MuJoCo twin renders this scene
      table_rgba = [0.8, 0.8, 0.78, 1.0]
      table_texture = "checker"              # "plain", "checker" or "grid"
      table_texture_rgba = [0.6, 0.6, 0.6, 1.0]
      light = 0.7                            # key-light intensity, 0..1.5
      object_shape = "box"                   # "sphere", "box" or "cylinder"
      object_size = 0.025                    # half-height (m): sphere radius, box half-edge, cylinder radius
      object_rgba = [0.2, 0.5, 0.9, 1.0]
      object_xy_min = [0.45, -0.15]          # the object is placed uniformly in this box (m, base frame) per demo
      object_xy_max = [0.62, 0.15]
      container = true                       # a small open box on the table
      container_rgba = [0.3, 0.3, 0.35, 1.0]
      container_xy_min = [0.40, -0.35]
      container_xy_max = [0.65, -0.20]

Without ``[[scenes]]`` the plan has ``n_scenes`` (default 8) scenes ``scene_01`` .. with objects ``object_01`` ..;
a scene without ``[scenes.twin]`` gets the twin variation of its position in the plan from
:data:`DEFAULT_TWIN_VARIATIONS`, so the twin's scenes always differ in table, light, object and placement.
"""

from __future__ import annotations

import dataclasses
import json
import re
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from robot.errors import ConfigError

TEXTURES = ("plain", "checker", "grid")
SHAPES = ("sphere", "box", "cylinder")
_ID = re.compile(r"^[A-Za-z0-9_.\-]+$")


class PlanError(ConfigError):
    """A collection plan is malformed; the message names the file and the field."""


RGBA = tuple[float, float, float, float]
XY = tuple[float, float]


@dataclasses.dataclass(frozen=True)
class TwinVariation:
    """How the twin renders one scene (base frame, metres; colours RGBA in [0, 1]).

    Attributes:
        table_rgba: table colour.
        table_texture: ``plain``, ``checker`` or ``grid``.
        table_texture_rgba: the texture's second colour (checks or grid lines).
        light: key-light intensity (the fill light and ambient follow it).
        object_shape: ``sphere``, ``box`` or ``cylinder`` (the body is still named ``ball``).
        object_size: half-height (m): sphere radius, box half-edge, cylinder radius and half-length.
        object_rgba: object colour.
        object_xy_min, object_xy_max: the box (m) the object's centre is drawn from, uniformly, per demo.
        container: whether a small open box stands on the table.
        container_rgba: its colour.
        container_xy_min, container_xy_max: the box its centre is drawn from per demo (kept clear of the object).
    """

    table_rgba: RGBA = (0.55, 0.42, 0.30, 1.0)
    table_texture: str = "plain"
    table_texture_rgba: RGBA = (0.45, 0.33, 0.22, 1.0)
    light: float = 0.7
    object_shape: str = "sphere"
    object_size: float = 0.03
    object_rgba: RGBA = (0.9, 0.2, 0.15, 1.0)
    object_xy_min: XY = (0.45, -0.15)
    object_xy_max: XY = (0.62, 0.15)
    container: bool = False
    container_rgba: RGBA = (0.3, 0.3, 0.35, 1.0)
    container_xy_min: XY = (0.40, -0.35)
    container_xy_max: XY = (0.65, -0.22)

    def to_json(self) -> str:
        return json.dumps(dataclasses.asdict(self), sort_keys=True)


#: Eight distinct twin scenes (table colour and texture, light, object shape and colour, placement ranges).
DEFAULT_TWIN_VARIATIONS: tuple[TwinVariation, ...] = (
    TwinVariation(),
    TwinVariation(
        table_rgba=(0.85, 0.85, 0.82, 1),
        table_texture="checker",
        table_texture_rgba=(0.55, 0.55, 0.55, 1),
        light=0.9,
        object_shape="box",
        object_size=0.025,
        object_rgba=(0.15, 0.45, 0.9, 1),
        object_xy_min=(0.48, -0.05),
        object_xy_max=(0.62, 0.18),
        container=True,
    ),
    TwinVariation(
        table_rgba=(0.25, 0.35, 0.30, 1),
        light=0.5,
        object_shape="cylinder",
        object_size=0.025,
        object_rgba=(0.95, 0.8, 0.1, 1),
        object_xy_min=(0.45, -0.18),
        object_xy_max=(0.58, 0.05),
    ),
    TwinVariation(
        table_rgba=(0.7, 0.55, 0.4, 1),
        table_texture="grid",
        table_texture_rgba=(0.3, 0.2, 0.12, 1),
        light=1.1,
        object_shape="sphere",
        object_size=0.028,
        object_rgba=(0.2, 0.75, 0.3, 1),
        container=True,
        container_rgba=(0.75, 0.2, 0.2, 1),
        container_xy_min=(0.40, 0.22),
        container_xy_max=(0.62, 0.35),
        object_xy_min=(0.46, -0.18),
        object_xy_max=(0.62, 0.08),
    ),
    TwinVariation(
        table_rgba=(0.15, 0.15, 0.18, 1),
        light=0.8,
        object_shape="box",
        object_size=0.022,
        object_rgba=(0.95, 0.95, 0.95, 1),
        object_xy_min=(0.50, -0.12),
        object_xy_max=(0.64, 0.12),
    ),
    TwinVariation(
        table_rgba=(0.9, 0.75, 0.55, 1),
        table_texture="checker",
        table_texture_rgba=(0.8, 0.5, 0.3, 1),
        light=0.6,
        object_shape="cylinder",
        object_size=0.022,
        object_rgba=(0.6, 0.2, 0.7, 1),
        container=True,
        container_rgba=(0.2, 0.6, 0.6, 1),
    ),
    TwinVariation(
        table_rgba=(0.5, 0.5, 0.55, 1),
        table_texture="grid",
        table_texture_rgba=(0.8, 0.8, 0.85, 1),
        light=1.3,
        object_shape="sphere",
        object_size=0.032,
        object_rgba=(0.95, 0.5, 0.1, 1),
        object_xy_min=(0.44, -0.02),
        object_xy_max=(0.60, 0.2),
    ),
    TwinVariation(
        table_rgba=(0.35, 0.22, 0.15, 1),
        light=0.75,
        object_shape="box",
        object_size=0.028,
        object_rgba=(0.9, 0.3, 0.55, 1),
        container=True,
        container_rgba=(0.85, 0.85, 0.3, 1),
        container_xy_min=(0.42, 0.22),
        container_xy_max=(0.62, 0.36),
    ),
)


@dataclasses.dataclass(frozen=True)
class Scene:
    """One scene of the plan.

    Attributes:
        scene_id: the scene's name: recorded as ``fp3_scene_name`` and, as DROID's integer ``scene_id``, through
            ``robot.episode.droid_scene_id``; a resumed session finds its episodes by the name.
        object_id: the object used in this scene (recorded per episode).
        setup: what the operator should set up (free text; shown before the scene starts).
        twin: how the twin renders it (ignored on the real robot).
    """

    scene_id: str
    object_id: str
    setup: str = ""
    twin: TwinVariation = dataclasses.field(default_factory=TwinVariation)


@dataclasses.dataclass(frozen=True)
class CollectionPlan:
    """What a collection session records.

    Attributes:
        task: the task id (recorded per episode; a resumed session counts only this task's episodes).
        instruction: the language instruction of every demo.
        scenes: the scenes, in the order they are collected.
        demos_per_scene: successful demos wanted per scene (FP3: 10); failures are kept but do not count.
        max_seconds: a demo that runs longer ends as a failure.
        building: DROID's ``building`` attribute.
        source: the file the plan came from.
    """

    task: str
    instruction: str
    scenes: tuple[Scene, ...]
    demos_per_scene: int = 10
    max_seconds: float = 60.0
    building: str = ""
    source: str = ""

    def __post_init__(self) -> None:
        where = self.source or "collection plan"
        if not self.scenes:
            raise PlanError(f"{where}: the plan has no scenes")
        ids = [s.scene_id for s in self.scenes]
        dupes = sorted({i for i in ids if ids.count(i) > 1})
        if dupes:
            raise PlanError(f"{where}: scene_id {dupes} appears more than once")
        from robot.episode import droid_scene_id

        by_droid: dict[int, str] = {}
        for i in ids:
            other = by_droid.setdefault(droid_scene_id(i), i)
            if other != i:
                # two names with one DROID integer (a hash collision, or "7" and "007"): DROID's tools would
                # see one scene
                raise PlanError(
                    f"{where}: scenes {other!r} and {i!r} have the same DROID scene_id {droid_scene_id(i)}; "
                    "rename one"
                )
        if self.demos_per_scene < 1:
            raise PlanError(f"{where}: demos_per_scene must be >= 1, got {self.demos_per_scene}")
        if not self.max_seconds > 0:
            raise PlanError(f"{where}: max_seconds must be positive, got {self.max_seconds}")

    @property
    def total_demos(self) -> int:
        return self.demos_per_scene * len(self.scenes)


_PLAN_KEYS = {"task", "instruction", "demos_per_scene", "max_seconds", "building", "n_scenes", "scenes"}
_SCENE_KEYS = {"scene_id", "object_id", "setup", "twin"}


def load_plan(path: str | Path) -> CollectionPlan:
    """Read a plan from TOML; every problem names the file and the field."""
    try:
        import tomllib
    except ImportError:  # Python 3.10: the same parser as the tomli package
        import tomli as tomllib

    p = Path(path)
    if p.is_dir():
        raise PlanError(
            f"collection plan {p} is a folder; give the plan's TOML file (see examples/plan.example.toml)"
        )
    try:
        data = tomllib.loads(p.read_text())
    except FileNotFoundError as e:
        raise PlanError(f"collection plan {p} does not exist (see examples/plan.example.toml)") from e
    except UnicodeDecodeError as e:
        raise PlanError(f"{p}: not a text (TOML) file ({e})") from None
    except OSError as e:
        raise PlanError(f"collection plan {p} cannot be read: {e}") from None
    except tomllib.TOMLDecodeError as e:
        raise PlanError(f"{p}: not valid TOML: {e}") from e
    return parse_plan(data, source=str(p))


def parse_plan(data: Mapping[str, Any], *, source: str = "collection plan") -> CollectionPlan:
    """A plan from the TOML's table (see the module docstring for the fields)."""
    unknown = sorted(set(data) - _PLAN_KEYS)
    if unknown:
        raise PlanError(f"{source}: unknown field(s) {unknown}; allowed: {sorted(_PLAN_KEYS)}")
    for key in ("task", "instruction"):
        if not isinstance(data.get(key), str) or not data[key].strip():
            raise PlanError(f"{source}: `{key}` must be a non-empty string")
    if not _ID.match(data["task"]):
        raise PlanError(f"{source}: task {data['task']!r} may use only letters, digits, '_', '-' and '.'")
    demos = _int(source, "demos_per_scene", data.get("demos_per_scene", 10))
    max_seconds = _float(source, "max_seconds", data.get("max_seconds", 60.0))
    building = data.get("building", "")
    if not isinstance(building, str):
        raise PlanError(f"{source}: `building` must be a string")
    raw_scenes = data.get("scenes")
    if raw_scenes is None:
        n = _int(source, "n_scenes", data.get("n_scenes", 8))
        if n < 1:
            raise PlanError(f"{source}: n_scenes must be >= 1, got {n}")
        raw_scenes = [
            {"scene_id": f"scene_{i + 1:02d}", "object_id": f"object_{i + 1:02d}"} for i in range(n)
        ]
    elif "n_scenes" in data:
        raise PlanError(f"{source}: give either `n_scenes` or `[[scenes]]`, not both")
    if not isinstance(raw_scenes, list):
        raise PlanError(f"{source}: `scenes` must be an array of tables ([[scenes]])")
    scenes = tuple(_scene(source, i, s) for i, s in enumerate(raw_scenes))
    return CollectionPlan(
        task=data["task"].strip(),
        instruction=data["instruction"].strip(),
        scenes=scenes,
        demos_per_scene=demos,
        max_seconds=max_seconds,
        building=building,
        source=source,
    )


def _scene(source: str, i: int, s: Any) -> Scene:
    where = f"{source}: scenes[{i}]"
    if not isinstance(s, Mapping):
        raise PlanError(f"{where} must be a table")
    unknown = sorted(set(s) - _SCENE_KEYS)
    if unknown:
        raise PlanError(f"{where}: unknown field(s) {unknown}; allowed: {sorted(_SCENE_KEYS)}")
    for key in ("scene_id", "object_id"):
        v = s.get(key)
        if not isinstance(v, str) or not _ID.match(v):
            raise PlanError(
                f"{where}.{key} must be a non-empty id of letters, digits, '_', '-' or '.', got {v!r}"
            )
    setup = s.get("setup", "")
    if not isinstance(setup, str):
        raise PlanError(f"{where}.setup must be a string")
    base = DEFAULT_TWIN_VARIATIONS[i % len(DEFAULT_TWIN_VARIATIONS)]
    twin = _variation(f"{where}.twin", s.get("twin", {}), base)
    return Scene(scene_id=s["scene_id"], object_id=s["object_id"], setup=setup, twin=twin)


def _variation(where: str, t: Any, base: TwinVariation) -> TwinVariation:
    if not isinstance(t, Mapping):
        raise PlanError(f"{where} must be a table")
    fields = {f.name: f for f in dataclasses.fields(TwinVariation)}
    unknown = sorted(set(t) - set(fields))
    if unknown:
        raise PlanError(f"{where}: unknown field(s) {unknown}; allowed: {sorted(fields)}")
    values: dict[str, Any] = {}
    for key, value in t.items():
        default = getattr(base, key)
        if isinstance(default, bool):
            if not isinstance(value, bool):
                raise PlanError(f"{where}.{key} must be true or false")
            values[key] = value
        elif isinstance(default, tuple):
            if (
                not isinstance(value, list)
                or len(value) != len(default)
                or not all(_is_num(x) for x in value)
            ):
                raise PlanError(f"{where}.{key} must be a list of {len(default)} numbers")
            values[key] = tuple(float(x) for x in value)
            if key.endswith("rgba") and not all(0.0 <= x <= 1.0 for x in values[key]):
                raise PlanError(f"{where}.{key} must be in [0, 1]")
        elif isinstance(default, float):
            values[key] = _float(where, key, value)
        else:
            if not isinstance(value, str):
                raise PlanError(f"{where}.{key} must be a string")
            values[key] = value
    v = dataclasses.replace(base, **values)
    if v.table_texture not in TEXTURES:
        raise PlanError(f"{where}.table_texture must be one of {TEXTURES}, got {v.table_texture!r}")
    if v.object_shape not in SHAPES:
        raise PlanError(f"{where}.object_shape must be one of {SHAPES}, got {v.object_shape!r}")
    if not 0.01 <= v.object_size <= 0.04:
        raise PlanError(
            f"{where}.object_size must be in [0.01, 0.04] m (the 2F-85 opens 85 mm), got {v.object_size}"
        )
    if not 0.0 < v.light <= 1.5:
        raise PlanError(f"{where}.light must be in (0, 1.5], got {v.light}")
    for lo, hi in (("object_xy_min", "object_xy_max"), ("container_xy_min", "container_xy_max")):
        if not all(a <= b for a, b in zip(getattr(v, lo), getattr(v, hi))):
            raise PlanError(f"{where}.{lo} must be <= {hi} on both axes")
    return v


def _is_num(x: Any) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool)


def _int(where: str, key: str, value: Any) -> int:
    if not isinstance(value, int) or isinstance(value, bool):
        raise PlanError(f"{where}: `{key}` must be an integer, got {value!r}")
    return value


def _float(where: str, key: str, value: Any) -> float:
    if not _is_num(value):
        raise PlanError(f"{where}: `{key}` must be a number, got {value!r}")
    return float(value)
