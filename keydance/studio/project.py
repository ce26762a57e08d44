"""The studio's edit as data: the JSON project file and the body of every generate and export.

A project is the whole edit, so that a saved file (or the page's own copy in the browser's
storage) loses nothing on a reload::

    {"format": "keydance-studio", "version": 1, "checkpoint": "melody",
     "keys": [{"clip": "DANCE_C_8", "frame": 100, "time": 0, "mirror": false,
               "pose": [[x, y, z], ...], "before": [[x, y, z], ...],
               "segment": {"path": "auto", "points": [], "speeds": {"trunk": 1.2}, "curve": null}},
              ...],
     "variants": 1, "pick": 0, "seed": 0, "follow": true}

- ``keys`` in timeline order: ``time`` is the key's frame in the dance (the first key's is 0),
  ``clip``/``frame`` where its pose comes from, ``mirror`` swaps left and right (about the
  vertical plane through the root along the pose's facing). ``pose`` and ``before`` (the clip's
  frames ``frame`` and ``frame - 1`` in the checkpoint skeleton's joint order, cm) are a copy the
  page keeps, so a project still loads where its clip is not open; the clip wins where it is.
- ``segment`` is the segment from this key to the next (the last key's is unused): ``path`` is
  ``auto`` (the clip's own path where both keys come from one clip in increasing order, else
  the model's prediction where the checkpoint serves it, else ``keys``), ``clip``,
  ``predicted`` (no trajectory: the model's), ``keys`` (a spline through the keys' roots) or
  ``drawn`` (through ``points``, (x, z) floor points in cm between the two keys' roots);
  ``speeds``: a multiplier per body part (``part_scale``); ``curve``: a speed multiplier over
  the segment's time (2 to 64 samples, evenly spaced; ``velocity_curve``), or null.
- ``variants`` candidates are generated (``synthesize(variants=K)``), ``pick`` is the one shown
  and exported, ``seed`` seeds them; ``follow`` is ``synthesize``'s following step.

The schema is pydantic's (FastAPI documents it on the OpenAPI page); ``check_project`` adds what a
schema cannot say (increasing times, lengths 5..400, the pick among the variants).
"""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator

from keydance.errors import KeydanceError
from keydance.skeleton import PART_NAMES
from keydance.synthesis.controls import MAX_LENGTH, MIN_LENGTH

FORMAT = "keydance-studio"
VERSION = 1
#: The most keys a project may have, and the most frames a dance may have.
MAX_KEYS = 64
MAX_FRAMES = 6000
#: The most candidates the studio generates at once (side by side on the page).
MAX_VARIANTS = 8
#: Speed multipliers (a part's slider, a curve sample) stay in [0, MAX_SPEED].
MAX_SPEED = 4.0
MAX_POINTS = 32
#: Coordinates of drawn points and embedded poses, cm (keydance.synthesis.controls.COORD).
MAX_COORD = 1e5

PATH_CHOICES = ("auto", "clip", "predicted", "keys", "drawn")
PartName = Literal["trunk", "left_arm", "right_arm", "left_leg", "right_leg"]
assert tuple(PartName.__args__) == PART_NAMES  # type: ignore[attr-defined]


class Segment(BaseModel):
    """The controls of the segment from a key to the next."""

    model_config = ConfigDict(extra="forbid")

    path: Literal["auto", "clip", "predicted", "keys", "drawn"] = "auto"
    points: list[tuple[float, float]] = Field(default_factory=list, max_length=MAX_POINTS,
                                              description="drawn path: (x, z) floor points, cm, between the keys")
    speeds: dict[PartName, float] = Field(default_factory=dict,
                                          description="a speed multiplier per body part (part_scale), 0..4")
    curve: list[float] | None = Field(default=None, min_length=2, max_length=64,
                                      description="a speed multiplier over the segment's time, evenly spaced")

    @field_validator("points")
    @classmethod
    def _points(cls, v):
        for x, z in v:
            for c in (x, z):
                if not (abs(c) <= MAX_COORD):
                    raise ValueError(f"drawn points must be finite cm within {MAX_COORD:g}")
        return v

    @field_validator("speeds")
    @classmethod
    def _speeds(cls, v):
        for name, s in v.items():
            if not (0.0 <= s <= MAX_SPEED):
                raise ValueError(f"speed of {name} must be in [0, {MAX_SPEED:g}], got {s!r}")
        return v

    @field_validator("curve")
    @classmethod
    def _curve(cls, v):
        if v is not None and not all(0.0 <= s <= MAX_SPEED for s in v):
            raise ValueError(f"curve samples must be in [0, {MAX_SPEED:g}]")
        return v


Pose = list[tuple[float, float, float]]


class Key(BaseModel):
    """A key pose on the timeline."""

    model_config = ConfigDict(extra="forbid")

    clip: str | None = Field(default=None, max_length=500, description="the clip's id (GET /api/clips)")
    frame: int = Field(default=0, ge=0, le=10_000_000, description="the frame of the clip")
    time: int = Field(ge=0, le=MAX_FRAMES, description="the key's frame in the dance")
    mirror: bool = False
    pose: Pose | None = Field(default=None, max_length=512,
                              description="the clip's frame, cm, checkpoint skeleton order (a copy)")
    before: Pose | None = Field(default=None, max_length=512, description="the clip's frame before it, cm")
    segment: Segment = Field(default_factory=Segment)

    @field_validator("pose", "before")
    @classmethod
    def _pose(cls, v):
        if v is not None:
            for p in v:
                if not all(abs(c) <= MAX_COORD for c in p):
                    raise ValueError(f"pose coordinates must be finite cm within {MAX_COORD:g}")
        return v


class Project(BaseModel):
    """The whole edit: keys, controls, checkpoint, variants."""

    model_config = ConfigDict(extra="forbid")

    format: Literal["keydance-studio"] = FORMAT
    version: Literal[1] = VERSION
    checkpoint: str = Field(max_length=200, description="a checkpoint name (GET /api/info)")
    keys: list[Key] = Field(default_factory=list, max_length=MAX_KEYS)
    variants: int = Field(default=1, ge=1, le=MAX_VARIANTS)
    pick: int = Field(default=0, ge=0, lt=MAX_VARIANTS)
    seed: int = Field(default=0, ge=0, le=2**31 - 1)
    follow: bool = True


def check_project(project: Project, need_keys: bool = True) -> Project:
    """What the schema cannot say, as one KeydanceError line; returns the project with its times
    starting at 0."""
    keys = project.keys
    if need_keys and len(keys) < 2:
        raise KeydanceError(f"a dance needs at least 2 keys, the project has {len(keys)}")
    if project.pick >= project.variants:
        raise KeydanceError(f"pick {project.pick} is not one of the {project.variants} variant(s)")
    if keys:
        t0 = keys[0].time
        for i, (a, b) in enumerate(zip(keys, keys[1:])):
            n = b.time - a.time
            if n <= 0:
                raise KeydanceError(f"key {i + 2} is at frame {b.time}, not after key {i + 1} (frame {a.time}); "
                                    "keys are in timeline order")
            if not MIN_LENGTH <= n <= MAX_LENGTH:
                raise KeydanceError(f"segment {i + 1} is {n} frames long; segments are {MIN_LENGTH} to "
                                    f"{MAX_LENGTH} frames")
        if keys[-1].time - t0 + 1 > MAX_FRAMES:
            raise KeydanceError(f"the dance is {keys[-1].time - t0 + 1} frames; the studio takes up to {MAX_FRAMES}")
        if t0:
            project = project.model_copy(deep=True)
            for k in project.keys:
                k.time -= t0
    for i, k in enumerate(project.keys):
        if k.clip is None and k.pose is None:
            raise KeydanceError(f"key {i + 1} has neither a clip nor a pose")
        if k.pose is not None and k.before is not None and len(k.before) != len(k.pose):
            raise KeydanceError(f"key {i + 1}: its 'before' pose has {len(k.before)} joints, its pose {len(k.pose)}")
    return project


def parse_project(doc) -> Project:
    """A project from a decoded JSON document; every way it can be wrong is one KeydanceError."""
    from pydantic import ValidationError

    if not isinstance(doc, dict):
        raise KeydanceError("a project file is a JSON object")
    if doc.get("format") not in (None, FORMAT):
        raise KeydanceError(f"not a keydance studio project (format {str(doc.get('format'))[:40]!r})")
    try:
        project = Project.model_validate(doc)
    except ValidationError as err:
        raise KeydanceError(f"project: {validation_line(err.errors())}") from None
    return check_project(project, need_keys=False)


def validation_line(errors) -> str:
    """pydantic's list of errors as one line: the first, where it is, and how many more."""
    if not errors:
        return "invalid"
    e = errors[0]
    if e.get("type") == "json_invalid":  # FastAPI's loc is then the character offset
        offset = next((p for p in e.get("loc", ()) if isinstance(p, int)), None)
        at = f" at character {offset}" if offset is not None else ""
        return f"the request body is not valid JSON{at}"
    where = ".".join(str(p) for p in e.get("loc", ()) if p != "body")
    msg = str(e.get("msg", "invalid")).replace("\n", " ")
    more = f" (and {len(errors) - 1} more)" if len(errors) > 1 else ""
    return f"{where + ': ' if where else ''}{msg}{more}"[:400]
