"""The transition schema: every field of one record declared once, as data.

One record is one completed (or failed) scoop (SPEC §3, paper Sec. 3). Records of one
continuous segment form an episode (``episode_id``), numbered by ``scoop_index`` from 1.

Crop frame (paper App. A.1): a 5 x 5 m action-frame crop on a (A, L) = (33, 25) grid.
``u`` runs along the heading, ``v`` to the left; the action entry is at u = v = 0.
Crop index ``[a, l]`` samples ``u_a = u0 + a * du`` and ``v_l = v0 + l * dv`` (see
``CropGrid``); world point = entry + u (cos h, sin h) + v (-sin h, cos h).

NaN policies:
- ``forbid``: never NaN (ids, masks, actions, transforms).
- ``masked:<mask>``: NaN allowed only where the boolean field ``<mask>`` is False.
- ``flagged``: NaN allowed only where ``outcome_measured`` is False or ``valid`` is False;
  a channel a domain does not measure is NaN and flagged, never filled with 0.
- ``allow``: NaN carries meaning (absent controller parameters).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any

import numpy as np

from pbdata.config import Config
from pbdata.errors import SchemaError

SCHEMA_VERSION = "1.0"

CROP_SHAPE = (33, 25)  # (A, L): along-track x lateral samples
OUTCOME_NAMES = ("bucket_volume_m3", "peak_force_kn", "boundary_flow_m3", "failure_volume_m3")
ACTION_NAMES = (
    "heading_sin",
    "heading_cos",
    "travel_m",
    "depth_m",
    "speed_mps",
    "curl_deg",
    "entry_x_m",
    "entry_y_m",
)
TRANSFORM_NAMES = ("x_m", "y_m", "heading_rad")
CONTROLLER_COUNT = 24  # MPM controller parameters (paper App. C.2)
CANDIDATE_COUNT = 7  # feasible candidates per decision state (paper App. E)


@dataclasses.dataclass(frozen=True)
class CropGrid(Config):
    """Geometry of the action-frame crop and the world map (paper App. A.1-A.2)."""

    u0_m: float = -1.0
    """Along-track coordinate of crop row a = 0 [m] (entry at u = 0)."""
    du_m: float = 5.0 / 32
    """Along-track sample spacing [m]; 33 samples span 5 m."""
    v0_m: float = -2.5
    """Lateral coordinate of crop column l = 0 [m] (left is +v)."""
    dv_m: float = 5.0 / 24
    """Lateral sample spacing [m]; 25 samples span 5 m."""
    world_size_m: float = 30.0
    """Side of the square world map [m]."""
    world_cell_m: float = 0.25
    """World map cell size [m]."""
    tile_m: float = 1.0
    """World tile side used by sparse reads [m]."""

    def __post_init__(self) -> None:
        for name in ("du_m", "dv_m", "world_size_m", "world_cell_m", "tile_m"):
            value = getattr(self, name)
            if not value > 0:
                raise SchemaError(f"CropGrid.{name} must be > 0, got {value}")

    @property
    def world_cells(self) -> int:
        return int(round(self.world_size_m / self.world_cell_m))


@dataclasses.dataclass(frozen=True)
class Field:
    """Declaration of one per-record field."""

    name: str
    dtype: str
    """numpy dtype name, or "str" for variable-length UTF-8 text."""
    shape: tuple[int, ...]
    """Per-record shape (the store adds the record axis in front)."""
    unit: str
    """SI unit, "1" for dimensionless, "-" for ids/labels/masks."""
    doc: str
    required: bool = True
    nan: str = "forbid"
    """NaN policy: forbid | allow | flagged | masked:<bool field>."""
    components: tuple[str, ...] = ()
    """Names of the last axis' entries, for vector fields."""

    @property
    def is_scalar(self) -> bool:
        return self.shape == ()

    @property
    def np_dtype(self) -> np.dtype:
        return np.dtype(object) if self.dtype == "str" else np.dtype(self.dtype)


def _f(name, dtype, shape, unit, doc, **kw) -> Field:
    return Field(name, dtype, tuple(shape), unit, doc, **kw)


FIELDS: tuple[Field, ...] = (
    # ids
    _f("episode_id", "int64", (), "-", "Continuous segment id; unique within a store."),
    _f("scoop_index", "int32", (), "-", "1-based position of the scoop within its segment."),
    _f("source", "str", (), "-", "Data source (e.g. minislope, mpm-10m, real-site-a)."),
    _f("scenario", "str", (), "-", "Scenario or panel name within the source."),
    _f("scene_seed", "int64", (), "-", "Seed of the scene (pile) the segment ran on."),
    _f("material_group", "int32", (), "kg/m3", "Material group label (reference density)."),
    _f("collection", "str", (), "-", "Collection wave label."),
    _f(
        "matched_group",
        "int64",
        (),
        "-",
        "Controlled matched group (identical crop and action across members); -1 if none.",
    ),
    # observation
    _f(
        "pre_height_m",
        "float32",
        CROP_SHAPE,
        "m",
        "Absolute pre-action height on the crop grid, (33, 25).",
        nan="masked:pre_valid",
    ),
    _f(
        "post_height_m",
        "float32",
        CROP_SHAPE,
        "m",
        "Absolute post-action height on the same crop grid, (33, 25).",
        nan="masked:post_valid",
    ),
    _f("pre_valid", "bool", CROP_SHAPE, "-", "Pre-action validity mask (scanned, visible)."),
    _f("post_valid", "bool", CROP_SHAPE, "-", "Post-action validity mask."),
    # registration and action
    _f(
        "action_to_world",
        "float64",
        (3,),
        "m, m, rad",
        "Rigid action-to-world transform: entry position and heading.",
        components=TRANSFORM_NAMES,
    ),
    _f(
        "action",
        "float32",
        (8,),
        "1, 1, m, m, m/s, deg, m, m",
        "Planned action: heading sin/cos, travel, depth, speed, curl, entry x/y.",
        components=ACTION_NAMES,
    ),
    _f(
        "controller",
        "float32",
        (CONTROLLER_COUNT,),
        "mixed",
        "MPM controller parameters (App. C.2); NaN where a domain has none.",
        required=False,
        nan="allow",
    ),
    _f(
        "controller_visible",
        "bool",
        (CONTROLLER_COUNT,),
        "-",
        "Which controller parameters models may read (the target payload is masked).",
        required=False,
    ),
    # outcome
    _f(
        "outcome",
        "float32",
        (4,),
        "m3, kN, m3, m3",
        "Measured [V, F, q, R]: bucket volume, peak force, boundary flow, failure volume.",
        nan="flagged",
        components=OUTCOME_NAMES,
    ),
    _f("outcome_measured", "bool", (4,), "-", "Which outcome channels the domain measures."),
    _f("valid", "bool", (), "-", "False for failed scoops, kept but excluded from targets."),
    _f("failure_reason", "str", (), "-", "Why an invalid scoop failed; empty when valid."),
    # optional
    _f(
        "candidate_action",
        "float32",
        (CANDIDATE_COUNT, 8),
        "as action",
        "Feasible candidate actions of a decision state, (7, 8); the executed one among them.",
        required=False,
        components=ACTION_NAMES,
    ),
    _f(
        "candidate_outcome",
        "float32",
        (CANDIDATE_COUNT, 4),
        "as outcome",
        "Simulated outcome of each candidate from the same pre-action world, (7, 4).",
        required=False,
        components=OUTCOME_NAMES,
    ),
    _f("split", "str", (), "-", "Named split assignment recorded by the source.", required=False),
)

FIELD_BY_NAME: dict[str, Field] = {f.name: f for f in FIELDS}
REQUIRED_FIELDS = tuple(f.name for f in FIELDS if f.required)
SCALAR_FIELDS = tuple(f.name for f in FIELDS if f.is_scalar)
EPISODE_CONSTANT = ("episode_id", "source", "scenario", "scene_seed", "material_group", "collection")


def _kind_ok(field: Field, arr: np.ndarray) -> bool:
    """Same-kind check: ints for ints, floats for floats, bools for bools, text for str."""
    if field.dtype == "str":
        return arr.dtype.kind in "OU" and all(isinstance(x, str) for x in arr.ravel())
    want = field.np_dtype.kind
    have = arr.dtype.kind
    if want == "f":
        return have == "f"
    if want in "iu":
        return have in "iu"
    return have == want


def check_array(field: Field, arr: Any, leading: tuple[int, ...] = ()) -> np.ndarray:
    """Coerce ``arr`` to ``field``'s dtype after checking kind and shape; raise SchemaError.

    ``leading`` is the expected leading shape (e.g. ``(N,)`` for N records).
    """
    a = np.asarray(arr)
    if field.dtype == "str" and a.dtype.kind == "U":
        a = a.astype(object)
    want_shape = tuple(leading) + field.shape
    if a.shape != want_shape:
        raise SchemaError(f"field '{field.name}': expected shape {want_shape}, got {a.shape}")
    if not _kind_ok(field, a):
        raise SchemaError(f"field '{field.name}': expected dtype {field.dtype}, got {a.dtype}")
    out = a.astype(field.np_dtype, copy=False)
    if field.np_dtype.kind in "iu" and not np.array_equal(out, a):
        raise SchemaError(f"field '{field.name}': values overflow {field.dtype}")
    return out


def nan_problems(columns: Mapping[str, np.ndarray]) -> list[str]:
    """Return one line per NaN-policy violation in ``columns`` (name -> (N, ...) array)."""
    problems = []
    for name, a in columns.items():
        field = FIELD_BY_NAME.get(name)
        if field is None or field.np_dtype.kind != "f":
            continue
        nan = np.isnan(a)
        if not nan.any():
            continue
        if field.nan == "allow":
            continue
        if field.nan == "forbid":
            bad = nan
        elif field.nan.startswith("masked:"):
            bad = nan & columns[field.nan.split(":", 1)[1]]
        elif field.nan == "flagged":
            allowed = ~columns["outcome_measured"] | ~columns["valid"][:, None]
            bad = nan & ~allowed.reshape(nan.shape)
        else:  # pragma: no cover - declaration error
            raise AssertionError(field.nan)
        if bad.any():
            first = int(np.argwhere(bad.reshape(len(a), -1).any(axis=1))[0, 0])
            problems.append(
                f"field '{name}': NaN not allowed by policy '{field.nan}' "
                f"({int(bad.sum())} values, first at record {first}); "
                "fix the generator or mark the channel unmeasured/invalid"
            )
    return problems


class Record:
    """One validated transition. ``values`` maps field name -> value; ``hidden`` holds
    simulator state models never receive (stored in the ``hidden/`` group).

    Construction checks every required field is present, no unknown field is given,
    shapes and dtypes match the schema, and NaN policies hold.
    """

    __slots__ = ("values", "hidden")

    def __init__(self, values: Mapping[str, Any], hidden: Mapping[str, Any] | None = None):
        missing = [n for n in REQUIRED_FIELDS if n not in values]
        if missing:
            raise SchemaError(f"record: missing required field(s) {missing}")
        unknown = [n for n in values if n not in FIELD_BY_NAME]
        if unknown:
            raise SchemaError(f"record: unknown field(s) {unknown}; known: see pbdata.schema.FIELDS")
        self.values = {n: check_array(FIELD_BY_NAME[n], v) for n, v in values.items()}
        if self.values["scoop_index"] < 1:
            raise SchemaError(f"field 'scoop_index': expected >= 1, got {self.values['scoop_index']}")
        if ("controller" in self.values) != ("controller_visible" in self.values):
            raise SchemaError("fields 'controller' and 'controller_visible' must be given together")
        cols = {n: v[None] for n, v in self.values.items()}
        problems = nan_problems(cols)
        if problems:
            raise SchemaError(problems[0].replace(" (1 values, first at record 0)", ""))
        self.hidden = {}
        for n, v in (hidden or {}).items():
            a = np.asarray(v)
            if a.dtype.kind not in "biuf":
                raise SchemaError(f"hidden field '{n}': expected a numeric array, got {a.dtype}")
            self.hidden[n] = a

    def __getitem__(self, name: str) -> np.ndarray:
        return self.values[name]


class Episode:
    """Records of one continuous segment, scoop_index 1..n in order, sharing ids."""

    __slots__ = ("records",)

    def __init__(self, records: list[Record]):
        if not records:
            raise SchemaError("episode: expected at least one record, got 0")
        first = records[0]
        for i, r in enumerate(records, start=1):
            if int(r["scoop_index"]) != i:
                raise SchemaError(
                    f"episode {first['episode_id']}: field 'scoop_index' expected {i}, "
                    f"got {r['scoop_index']}"
                )
            for n in EPISODE_CONSTANT:
                if r[n] != first[n]:
                    raise SchemaError(
                        f"episode {first['episode_id']}: field '{n}' must be constant, "
                        f"got {first[n]!r} and {r[n]!r}"
                    )
            if set(r.values) != set(first.values) or set(r.hidden) != set(first.hidden):
                raise SchemaError(
                    f"episode {first['episode_id']}: records carry different field sets"
                )
        self.records = records

    def __len__(self) -> int:
        return len(self.records)

    def columns(self) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
        """Stack records: field -> (n, ...) arrays, for data and hidden."""
        names = self.records[0].values.keys()
        data = {n: np.stack([r.values[n] for r in self.records]) for n in names}
        for n in names:
            data[n] = data[n].astype(FIELD_BY_NAME[n].np_dtype, copy=False)
        hidden = {n: np.stack([r.hidden[n] for r in self.records]) for n in self.records[0].hidden}
        return data, hidden


def markdown_table() -> str:
    """The field table of docs/schema.md, rendered from FIELDS (a test keeps them equal)."""
    rows = ["| field | dtype | per-record shape | unit | required | NaN policy | meaning |", "|---|---|---|---|---|---|---|"]
    for f in FIELDS:
        shape = "()" if not f.shape else "(" + ", ".join(map(str, f.shape)) + ")"
        doc = f.doc + (f" Components: {', '.join(f.components)}." if f.components else "")
        rows.append(f"| `{f.name}` | {f.dtype} | {shape} | {f.unit} | {'yes' if f.required else 'no'} | {f.nan} | {doc} |")
    return "\n".join(rows)
