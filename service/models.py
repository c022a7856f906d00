"""Request and response bodies of the HTTP API (DESIGN §4), one model per purpose.

Input models forbid unknown members and non-finite numbers, so a typo or a NaN is refused with the
field named rather than ignored.
"""

from __future__ import annotations

from datetime import datetime
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field

from service.store import BakeStatus

Finite = Annotated[float, Field(allow_inf_nan=False)]
Vec3 = tuple[Finite, Finite, Finite]
# positions are stored as float32 (DESIGN §3): a coordinate beyond its range cannot be baked
F32_MAX = 3.4028234663852886e38
Coordinate = Annotated[float, Field(allow_inf_nan=False, ge=-F32_MAX, le=F32_MAX)]
Position = tuple[Coordinate, Coordinate, Coordinate]
Colour = tuple[Annotated[float, Field(ge=0, allow_inf_nan=False)], ...]
RGB = Annotated[Colour, Field(min_length=3, max_length=3)]


# JSON bodies (layouts, bakes, sample points) are refused above this size before they are parsed
MAX_JSON_BYTES = 64 * 1024 * 1024


class Input(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)


class Output(BaseModel):
    model_config = ConfigDict(extra="allow")


# ---- scene settings (the `settings` part of an upload) ----------------------------------------------

BakeMode = Annotated[Literal["all", "indirect"], Field(
    description="`indirect` leaves out the light's direct arrival at the probe and keeps its bounces, "
                "for lights the engine draws itself")]


class BlackSky(Input):
    type: Literal["black"]
    bake: BakeMode = "all"


class UniformSky(Input):
    type: Literal["uniform"]
    radiance: RGB
    bake: BakeMode = "all"


class GradientSky(Input):
    type: Literal["gradient"]
    zenith: RGB
    horizon: RGB
    ground: RGB
    bake: BakeMode = "all"


class EquirectSky(Input):
    type: Literal["equirect"]
    image: str = Field(min_length=1, description="name of an image file inside the upload")
    scale: Annotated[float, Field(gt=0, allow_inf_nan=False)] = 1.0
    bake: BakeMode = "all"


class Sun(Input):
    direction: Vec3 = Field(description="the direction the light travels")
    irradiance: RGB
    angular_diameter_deg: Annotated[float, Field(ge=0, le=90, allow_inf_nan=False)] = 0.53
    bake: BakeMode = "all"


class PointLightSpec(Input):
    type: Literal["point"]
    position: Vec3
    intensity: RGB
    range: Finite | None = None
    bake: BakeMode = "all"


class SpotLightSpec(Input):
    type: Literal["spot"]
    position: Vec3
    direction: Vec3
    intensity: RGB
    inner_cone_deg: Annotated[float, Field(ge=0, le=90, allow_inf_nan=False)] = 0.0
    outer_cone_deg: Annotated[float, Field(gt=0, le=90, allow_inf_nan=False)] = 45.0
    range: Finite | None = None
    bake: BakeMode = "all"


class DirectionalLightSpec(Input):
    type: Literal["directional"]
    direction: Vec3
    irradiance: RGB
    angular_diameter_deg: Annotated[float, Field(ge=0, le=90, allow_inf_nan=False)] = 0.0
    bake: BakeMode = "all"


class MaterialOverride(Input):
    albedo: RGB | None = None
    emission: RGB | None = None
    bake: BakeMode = Field(default="all", description="for the material's emission, as for a light")


class SceneSettings(Input):
    """The `settings` part of a scene upload; every member optional, with no sky the sky is black.

    This model documents the schema; the bake engine's loader validates it (`worker.settings`).
    """

    sky: Annotated[BlackSky | UniformSky | GradientSky | EquirectSky, Field(discriminator="type")] | None = None
    sun: Sun | None = None
    lights: list[Annotated[PointLightSpec | SpotLightSpec | DirectionalLightSpec,
                           Field(discriminator="type")]] | None = None
    materials: dict[str, MaterialOverride] | None = None
    emission_scale: Annotated[float, Field(ge=0, allow_inf_nan=False)] = Field(
        default=1.0, description="multiplies the emission the file gives its materials (not an override's)")
    exposure: Annotated[float, Field(ge=-64, le=64, allow_inf_nan=False)] = Field(
        default=0.0, description="EV stops: everything the probes record is scaled by 2**exposure")


class SceneUpload(BaseModel):
    """The multipart body of `POST /v1/scenes` (documented; parsed by a streaming reader)."""

    model_config = ConfigDict(extra="forbid")

    file: bytes = Field(json_schema_extra={"format": "binary"},
                        description="glb, gltf with embedded buffers, obj (or a zip of obj + mtl), ply")
    settings: str | None = Field(default=None, description="JSON text of `SceneSettings`",
                                 json_schema_extra={"contentMediaType": "application/json"})


class Bounds(Output):
    min: tuple[float, float, float]
    max: tuple[float, float, float]


class SceneInfo(Output):
    id: str = Field(description="`sha256:<hex>` of the loaded scene; the same upload gives the same id")
    triangles: int
    bounds: Bounds
    materials: list[str]
    lights: list[dict[str, Any]]
    warnings: list[str]


# ---- layouts ----------------------------------------------------------------------------------------


class GridSpec(Input):
    """Ranges (min < max, positive resolution or spacing) are checked by `lightprobes.layout`."""

    min: Position
    max: Position
    resolution: int | tuple[int, int, int] | None = Field(
        default=None, description="cells per axis (nx, ny, nz); probes sit on the (nx+1)(ny+1)(nz+1) corners")
    spacing: Finite | tuple[Finite, Finite, Finite] | None = Field(
        default=None, description="probe spacing instead of resolution, one number or three")


class BoundsSpec(Input):
    min: Position
    max: Position


class AutoSpec(Input):
    """Automatic placement by geometry, and by lighting error with `target_error` (docs/placement.md);
    every field optional, ranges checked by `worker.placement`."""

    bounds: BoundsSpec | None = Field(default=None, description="default: the scene's bounds")
    min_spacing: Finite | None = Field(default=None, description="finest octree cell (default max_spacing / 4)")
    max_spacing: Finite | None = Field(default=None, description="coarsest cell (default: largest extent / 8)")
    max_probes: int | None = Field(default=None, description="budget of generated probes (default 4096)")
    target_error: Finite | None = Field(
        default=None, description="insert probes where the volume's surface irradiance misses the traced one, "
                                  "until this estimated relative surface error or the budget")
    seed: int | None = Field(default=None, description="placement by lighting's random numbers (default 0; "
                                                       "inline in a bake: the bake's seed)")


class LayoutSpec(Input):
    """Any combination of a grid, automatic placement, explicit points and removals (indices into
    grid + auto + points). `auto` needs `scene`, which a layout inline in a bake takes from the bake."""

    grid: GridSpec | None = None
    auto: AutoSpec | None = None
    scene: str | None = Field(default=None, description="the scene `auto` places probes in, `sha256:<hex>`")
    points: list[Position] = Field(default_factory=list)
    remove: list[int] = Field(default_factory=list)


class LayoutInfo(Output):
    id: str
    probe_count: int
    tet_count: int
    warnings: list[str]
    placement: dict[str, Any] | None = Field(
        default=None, description="placement by lighting's report: estimated surface error before and after, "
                                  "probes per pass and where they went (docs/placement.md)")


# ---- bakes ------------------------------------------------------------------------------------------


class QualitySpec(Input):
    """A preset with explicit fields overriding it; ranges are checked by the bake engine."""

    preset: str | None = Field(default=None, description="preview, draft, production (default) or reference")
    rays_per_probe: int | None = None
    max_bounces: int | None = None
    depth_resolution: int | None = None
    target_error: Finite | None = Field(default=None, description="adaptive sampling stops below this")
    seed: int | None = None
    estimator: str | None = Field(default=None, description="path (default) or cache: final gathering on a surface "
                                                              "irradiance cache, a bake stage of its own (docs/estimators.md)")
    cache_cell: Finite | None = Field(default=None, description="cache cell edge as a fraction of the probe spacing")
    cache_points_per_probe: int | None = Field(default=None, description="cache points traced from each valid probe")
    cache_seed_points_per_probe: int | None = Field(
        default=None, description="seed cache points (full paths) per valid probe, on which the cache's paths end; "
                                  "0: the cache in one pass")
    guiding: bool | None = Field(
        default=None, description="camera rays drawn where each probe's first rounds found its light "
                                  "(docs/estimators.md); off by default")


class BakeCreate(Input):
    scene: str = Field(description="a scene id, `sha256:<hex>`")
    layout: str | LayoutSpec = Field(description="a layout id or an inline layout")
    quality: QualitySpec = Field(default_factory=QualitySpec)
    base: str | None = Field(default=None, pattern=r"^bk_[0-9a-f]{1,64}$",
                             description="a succeeded bake of an earlier version of the scene: probes the edit "
                                         "cannot reach keep its results (docs/incremental.md)")


class StageInfo(Output):
    name: str
    done: int
    total: int


class BakeInfo(Output):
    id: str
    status: BakeStatus
    scene: str
    layout: str
    quality: dict[str, Any] = Field(description="the resolved quality the bake runs with")
    stages: list[StageInfo]
    progress: float = Field(ge=0, le=1)
    created: datetime
    started: datetime | None
    finished: datetime | None
    error: str | None


class BakeList(Output):
    items: list[BakeInfo]


class TextureEntry(Output):
    name: str
    width: int
    height: int
    depth: int
    format: str
    type: str
    byte_length: int
    sha256: str


class TextureManifest(Output):
    textures: list[TextureEntry]


class SampleRequest(Input):
    points: list[Position] = Field(min_length=1)
    normals: list[Vec3] = Field(min_length=1, description="one per point; need not be unit length")


class SampleResult(Output):
    irradiance: list[tuple[float, float, float]]
    tet: list[int] = Field(description="the tetrahedron of the volume's mesh at each (biased) point (the nearest one "
                                   "outside the hull)")
    probes: list[list[int]] = Field(description="the probes each point was blended from: its tet's four, or, on a "
                                                "volume that names its layout grid, the eight corners of its lattice "
                                                "cell (x fastest, then y, then z), and on a refined grid after them "
                                                "the added probes of its half cell that weigh")
    weights: list[list[float]] = Field(description="the final weight of each of `probes`, summing to 1 (some "
                                                   "negative where a lattice extrapolates beyond its grid)")


class BakeReport(Output):
    """The quality report of DESIGN §4; extra members are kept as the bake wrote them."""

    probes: dict[str, int] | None = Field(default=None, description="probe counts by flag")
    error: dict[str, float] | None = Field(default=None, description="statistics of `probe_error`")
    stage_seconds: dict[str, float] | None = None
    rays_traced: int | None = None
    workers: int | None = None


class Health(Output):
    status: Literal["ok"]
    version: str
