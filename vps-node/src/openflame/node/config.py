"""Named configurations (hloc's ``confs``) and the node's settings from a file and the environment.

A *named configuration* fixes the feature extractor, the retrieval descriptor and their
options; a map is built with one and the server must use the same one (the bundle records it).
*Settings* are the server's knobs; precedence: defaults < settings file (TOML or JSON) <
environment variables ``OPENFLAME_NODE_<FIELD>`` < explicit command-line flags.
"""

from __future__ import annotations

import copy
import json
from pathlib import Path
from typing import Any, ClassVar, Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator
from pydantic_settings import SettingsConfigDict

from openflame.protocol.access import DEFAULT_MAX_LIFETIME_S
from openflame.protocol.manifest import DEFAULT_MAX_IMAGE_BYTES, DEFAULT_MAX_PIXELS
from openflame.server.settings import PartSettings, SettingsError

CONFS: dict[str, dict[str, Any]] = {
    # The default: COLMAP SIFT, no model files; retrieval ranks every map image (small maps).
    "sift": {
        "features": {"name": "sift", "resize_max": 1024, "conf": {"max_num_features": 4096}},
        "retrieval": {"name": "none", "conf": {}},
    },
    # SIFT with the MobileNetV2-GeM global descriptor: retrieval and a place gate.
    "sift-gem": {
        "features": {"name": "sift", "resize_max": 1024, "conf": {"max_num_features": 4096}},
        "retrieval": {"name": "gem", "conf": {}},
    },
    # XFeat. Map images: score maps averaged over 4 pixel shifts and three image scales (see
    # extractors/xfeat.py; about 5x the single-pass time, SfM-grade keypoints). Queries: one
    # pass (``query_conf``), as accurate against such a map in the leave-one-out test.
    "xfeat": {
        "features": {
            "name": "xfeat",
            "resize_max": 1024,
            "conf": {"top_k": 4096, "shifts": [[4, 0], [0, 4], [4, 4]], "scales": [1.0, 0.6, 0.36]},
            "query_conf": {"shifts": [], "scales": [1.0]},
            # Two-view verification threshold (px): at COLMAP's 4 px, XFeat's matches of repeated
            # structures one period off along the epipolar lines pass and bend the map by 1-5 deg.
            "verify_max_error": 2.0,
        },
        "retrieval": {"name": "gem", "conf": {}},
    },
    # The same maps; queries at 800 px long side, faster for phones' uploads.
    "xfeat-800": {
        "features": {
            "name": "xfeat",
            "resize_max": 1024,
            "query_resize_max": 800,
            "conf": {"top_k": 4096, "shifts": [[4, 0], [0, 4], [4, 4]], "scales": [1.0, 0.6, 0.36]},
            "query_conf": {"shifts": [], "scales": [1.0]},
            "verify_max_error": 2.0,
        },
        "retrieval": {"name": "gem", "conf": {}},
    },
}
DEFAULT_CONF = "sift"


def get_conf(name: str) -> dict[str, Any]:
    if name not in CONFS:
        raise ValueError(f"unknown configuration {name!r}; known: {', '.join(sorted(CONFS))}")
    return copy.deepcopy(CONFS[name])


class AccessSettings(BaseModel):
    """Who may localize: everyone (``public``) or holders of a token the organization issued."""

    model_config = ConfigDict(extra="forbid")

    mode: Literal["public", "token"] = Field(
        default="public", description="public: anyone may localize; token: a JWT from the issuer"
    )
    issuer_keys: list[str] = Field(
        default_factory=list, description="Ed25519 public keys (64 hex) of the token issuer; several during rotation"
    )
    issuer: str | None = Field(default=None, description="expected 'iss' claim, and the manifest's token_issuer")
    leeway_s: float = Field(default=30.0, ge=0, le=600, description="clock skew tolerated on exp/nbf")
    max_token_lifetime_s: float = Field(
        default=DEFAULT_MAX_LIFETIME_S,
        ge=60,
        description="tokens living longer (exp - iat, or exp - now without iat) are refused as too_long",
    )
    write_scope: str = Field(
        default="waypoints:write",
        min_length=1,
        max_length=64,
        pattern=r"^[!#-\[\]-~]+$",
        description="scope (in the token's space-separated 'scope' claim) that lets a token from the issuer "
        "write waypoints; any mode (a public map needs issuer_keys for it)",
    )

    @model_validator(mode="after")
    def _keys(self) -> AccessSettings:
        from openflame.protocol.keys import PublicKey

        if self.mode == "token" and not self.issuer_keys:
            raise ValueError("access.mode 'token' needs access.issuer_keys")
        for k in self.issuer_keys:
            PublicKey(k)  # raises on a malformed key: fail at start, not per request
        return self


class PrivacySettings(BaseModel):
    """Query-image retention; published as the manifest's privacy field (protocol section 8)."""

    model_config = ConfigDict(extra="forbid")

    retention_days: int = Field(default=0, ge=0, le=3650, description="0: query images are never stored")
    store_dir: Path | None = Field(default=None, description="where kept query images go (needed when retention > 0)")

    @model_validator(mode="after")
    def _dir(self) -> PrivacySettings:
        if self.retention_days > 0 and self.store_dir is None:
            raise ValueError("privacy.retention_days > 0 needs privacy.store_dir")
        return self


class RegistrationSettings(BaseModel):
    """Self-registration with a registry (protocol section 14); off when ``registry_url`` is unset."""

    model_config = ConfigDict(extra="forbid")

    registry_url: str | None = Field(default=None, description="base URL of the registry API")
    apex: str | None = Field(default=None, description="the registry's apex (signed into each request)")
    key_file: Path | None = Field(default=None, description="the node's Ed25519 key (PKCS#8 PEM), enrolled by its org")
    name: str | None = Field(default=None, description="human-readable service name (default: the service id)")
    endpoint_url: str | None = Field(default=None, description="the public base URL clients reach this node at")
    coverage: dict[str, Any] | None = Field(
        default=None, description="protocol Coverage: {geometry, building?, levels?, ...}"
    )
    coverage_file: Path | None = Field(default=None, description="a JSON file holding the coverage instead")
    building: str | dict[str, Any] | None = Field(
        default=None,
        description="the building the coverage lies in: its id, or {id, name?, osm?}; replaces coverage.building",
    )
    levels: list[str | dict[str, Any]] | None = Field(
        default=None,
        description="the levels covered, each 'NAME:ORDINAL:MIN_M:MAX_M[:DATUM]' or {name, ordinal, altitude}; "
        "replaces coverage.levels",
    )
    capabilities: dict[str, Any] = Field(default_factory=dict, description="merged over what the node derives")
    renew_fraction: float = Field(default=0.5, gt=0.05, lt=0.95, description="renew after this part of the lease")
    lease_s: float = Field(default=300.0, ge=10, description="assumed lease when the registry does not say")
    backoff_initial_s: float = Field(default=1.0, gt=0, description="first retry delay while the registry is away")
    backoff_max_s: float = Field(default=60.0, gt=0, description="longest retry delay (doubling from the first)")
    timeout_s: float = Field(default=10.0, gt=0, description="deadline of one request to the registry")

    @field_validator("levels", mode="before")
    @classmethod
    def _levels_env(cls, v: Any) -> Any:
        if isinstance(v, str):  # from the environment: a JSON list, or levels separated by commas
            v = json.loads(v) if v.lstrip().startswith("[") else [x.strip() for x in v.split(",") if x.strip()]
        return v

    @model_validator(mode="after")
    def _levels(self) -> RegistrationSettings:
        from openflame.protocol.levels import LevelSpecError, building_from, levels_from

        try:
            if self.levels is not None:
                levels_from(self.levels)
            if self.building is not None:
                building_from(self.building)
        except LevelSpecError as e:
            raise ValueError(f"registration: {e}") from None
        if self.levels and self.building is None and self.coverage is None and self.coverage_file is None:
            raise ValueError("registration.levels need registration.building (or a coverage naming the building)")
        return self

    @model_validator(mode="after")
    def _complete(self) -> RegistrationSettings:
        if self.registry_url:
            missing = [f for f in ("apex", "key_file", "endpoint_url") if getattr(self, f) is None]
            if self.coverage is None and self.coverage_file is None:
                missing.append("coverage (or coverage_file)")
            if missing:
                raise ValueError(f"registration.registry_url is set but {', '.join(missing)} missing")
        return self


class WaypointSettings(BaseModel):
    """Waypoints tagged on the map (docs/protocol.md §18): where they are kept and how many."""

    model_config = ConfigDict(extra="forbid")

    file: Path | None = Field(
        default=None, description="the waypoints file (default: beside the map bundle, <map>.waypoints.json)"
    )
    max_waypoints: int = Field(default=1000, ge=1, le=100_000, description="most waypoints one map holds")
    max_body_bytes: int = Field(default=16384, ge=1024, le=1_048_576, description="largest waypoint write body")


class ScanSettings(BaseModel):
    """Scans uploaded from the node's Scan page (/scan, docs/node-guide.md "The Scan page")."""

    model_config = ConfigDict(extra="forbid")

    enabled: bool = Field(default=True, description="accept scans (a write token) and build maps from them")
    dir: Path | None = Field(
        default=None, description="where scans and their maps go (default: <map>.scans beside the map)"
    )
    max_frames: int = Field(default=200, ge=2, le=2000, description="most frames one scan holds")
    max_frame_bytes: int = Field(default=2_000_000, ge=1024, le=50_000_000, description="largest frame upload (JPEG)")
    max_scan_bytes: int = Field(default=200_000_000, ge=4096, description="most bytes of frames one scan holds")
    max_scans: int = Field(default=20, ge=1, le=1000, description="most scans kept on the node")
    conf: str | None = Field(
        default=None, description="feature configuration of the maps built (default: the served map's)"
    )


class WebSettings(BaseModel):
    """The node page (served at /): its map tiles and the map data it shows."""

    model_config = ConfigDict(extra="forbid")

    enabled: bool = Field(default=True, description="serve the node page at / and its map data routes")
    assets_dir: Path | None = Field(
        default=None,
        description="a folder with the built pages in node/; default $OPENFLAME_WEB_DIR, else the package's",
    )
    tile_url: str | None = Field(
        default=None,
        pattern=r"^https?://[^\s]+$",
        description="map tile URL template ({z}/{x}/{y}) for the coverage map; none: a plain background",
    )
    tile_attribution: str = Field(default="", max_length=300, description="attribution shown with the tiles")
    max_points: int = Field(
        default=200_000, ge=1000, le=5_000_000, description="most 3D points /v1/map/points sends (evenly thinned)"
    )


class NodeSettings(PartSettings):
    """The localization server's settings (:class:`openflame.server.settings.PartSettings`):
    ``--config`` or ``$OPENFLAME_NODE_CONFIG`` (TOML table ``[node]``, or JSON), then
    ``OPENFLAME_NODE_*`` variables (a section as JSON, or ``OPENFLAME_NODE_ACCESS__MODE``), then
    flags. Every setting: docs/node-guide.md#settings."""

    model_config = SettingsConfigDict(env_prefix="OPENFLAME_NODE_", extra="forbid", env_nested_delimiter="__")
    file_table: ClassVar[str] = "node"
    docs: ClassVar[str] = "docs/node-guide.md#settings"

    map: Path | None = Field(default=None, description="map bundle directory")
    map_watch_s: float = Field(
        default=2.0,
        ge=0.0,
        description="how often the node looks for a new map version (`node update`, `align --replace`) "
        "and swaps it in without dropping a request; 0: never",
    )
    service_id: str | None = Field(default=None, description="echoed in answers")
    host: str = Field(default="127.0.0.1", description="address `node serve` listens on")
    port: int = Field(default=8080, ge=1, le=65535, description="port `node serve` listens on")
    max_image_bytes: int = Field(
        default=DEFAULT_MAX_IMAGE_BYTES, ge=1024, description="largest accepted upload (the manifest's default)"
    )
    max_pixels: int = Field(
        default=DEFAULT_MAX_PIXELS,
        ge=1024,
        description="largest accepted width x height in 8-bit RGB pixels: a pixel stored in more than 3 bytes "
        "counts as bytes / 3 (16-bit RGB: 2, 8-bit RGBA: 4/3); the manifest's default",
    )
    top_k: int = Field(default=5, ge=1, description="map images retrieved per query")
    place_gate: float | None = Field(
        default=None,
        ge=-1.0,
        le=1.0,
        description="out_of_coverage when the best global-descriptor cosine is below; "
        "default: the map's calibrated threshold (gate.json), else 0.5",
    )
    confidence_method: Literal["auto", "inlier", "render"] = Field(
        default="auto", description="auto: render-compare when the map is calibrated for it, else inlier"
    )
    gps_check: bool = Field(
        default=True,
        description="a request whose GPS error circle (gps_sigmas x accuracy_m + gps_margin_m) misses the "
        "registered coverage gets out_of_coverage before its image is decoded",
    )
    gps_sigmas: float = Field(default=3.0, ge=1.0, description="multiples of the fix's accuracy_m the check allows")
    gps_margin_m: float = Field(default=25.0, ge=0.0, description="metres the check adds (indoor fixes wander)")
    min_confidence: float = Field(
        default=0.5,
        ge=0.0,
        le=1.0,
        description="a pose whose confidence is below is answered 'uncertain', not 'ok' (for a calibrated map: "
        "P(pose right) below this)",
    )
    min_inliers: int = Field(default=30, ge=4, description="fewer PnP inliers give status failed")
    ransac_max_error: float = Field(default=12.0, gt=0, description="PnP inlier threshold in pixels")
    ransac_seed: int = Field(default=0, description="fixed seed: the same request gives the same pose")
    estimate_focal_length: bool = Field(
        default=False, description="treat the request's focal length as a guess and estimate it (uncalibrated photos)"
    )
    pnp_threads: int = Field(default=1, ge=1, description="threads of one PnP RANSAC")
    workers_threads: int = Field(default=8, ge=1, description="requests processed at once")
    # Admission control on /v1/localize (docs/node-guide.md "Admission").
    max_decoded_pixels: int = Field(
        default=4_194_304,
        ge=1024,
        description="largest image decoded, in 8-bit RGB pixels, after a JPEG's reduced decoding to the size "
        "localization uses (a PNG decodes at full size); larger uploads are refused before decoding",
    )
    max_inflight: int | None = Field(
        default=None,
        ge=1,
        description="localizations decoded and run at once (default: the cores, at most workers_threads)",
    )
    max_queued: int | None = Field(
        default=None, ge=0, description="localizations waiting for a place (default: max_inflight); more get 503"
    )
    queue_wait_s: float = Field(default=5.0, gt=0, description="longest wait for a place, then 503 with Retry-After")
    max_per_client: int | None = Field(
        default=None,
        ge=1,
        description="places (running or queued) one client, by token or else by address, may hold "
        "(default: half of max_inflight + max_queued, at least 1)",
    )
    api_docs: bool = Field(
        default=False,
        description="serve /docs and /redoc (Swagger UI and ReDoc, whose scripts come from a public CDN); "
        "/openapi.json is always served",
    )
    trim_memory: bool = Field(default=True, description="give freed memory back to the system when the node is idle")
    # The hot path (docs/node-guide.md "Hot path"). Each request runs on one core, so concurrent
    # requests use the others; the values of before are openflame.testbed.baselines'.
    query_max_keypoints: int | None = Field(
        default=2048, ge=64, description="local features kept per query, best first (None: the configuration's)"
    )
    query_options: dict[str, dict[str, Any]] = Field(
        default_factory=lambda: {"sift": {"first_octave": 0, "upsample_below": 800, "processes": "auto"}},
        description="per extractor, options merged over the map configuration's query options",
    )
    query_retry: bool = Field(
        default=True,
        description="a query the fast extraction leaves without a pose or under 2 x min_inliers inliers is "
        "extracted again with the map configuration's own query options",
    )
    point_matching: list[str] = Field(
        default_factory=lambda: ["xfeat"],
        description="extractors whose queries are matched against one mean descriptor per 3D point of the "
        "retrieved images, not against each retrieved image's descriptors",
    )
    library_threads: int = Field(
        default=1, ge=0, description="threads of numpy's BLAS and OpenCV, process-wide (0: theirs, one per core)"
    )
    access: AccessSettings = AccessSettings()
    privacy: PrivacySettings = PrivacySettings()
    registration: RegistrationSettings = RegistrationSettings()
    waypoints: WaypointSettings = WaypointSettings()
    scan: ScanSettings = ScanSettings()
    web: WebSettings = WebSettings()
    cors_origins: list[str] | None = Field(
        default=None,
        description="browser origins that may call /v1/localize and read /v1/waypoints ('*' = any); default: any "
        "for a public map, none for a token map",
    )

    @field_validator("cors_origins", mode="before")
    @classmethod
    def _origins(cls, v: Any) -> Any:
        if isinstance(v, str):  # from the environment: JSON list or comma-separated
            v = json.loads(v) if v.lstrip().startswith("[") else [o.strip() for o in v.split(",") if o.strip()]
        for o in v or []:
            if o != "*" and (not str(o).startswith(("https://", "http://")) or str(o).rstrip("/").count("/") != 2):
                raise ValueError(f"origin {o!r} must be '*' or scheme://host[:port], e.g. https://app.example")
        return None if v is None else [str(o).rstrip("/") for o in v]

    def browser_origins(self) -> list[str]:
        """The origins /v1/localize answers (see ``cors_origins``)."""
        if self.cors_origins is not None:
            return self.cors_origins
        return ["*"] if self.access.mode == "public" else []


def configured_coverage(settings: NodeSettings) -> dict[str, Any] | None:
    """The coverage the node registers (``registration.coverage`` or the file it names), or None."""
    r = settings.registration
    cov = r.coverage
    if cov is None and r.coverage_file is not None:
        try:
            cov = json.loads(Path(r.coverage_file).read_text(encoding="utf-8"))
        except (OSError, ValueError) as e:
            raise SettingsError(f"registration.coverage_file: {r.coverage_file}: {e}") from None
    if cov is None or (r.building is None and r.levels is None):
        return cov
    from openflame.protocol.levels import LevelSpecError, building_from, levels_from, merge_into_coverage

    if not isinstance(cov, dict):
        raise SettingsError("registration.coverage: a JSON object (protocol Coverage)")
    try:
        b = building_from(r.building) if r.building is not None else None
        return merge_into_coverage(cov, b, levels_from(r.levels) if r.levels is not None else None)
    except LevelSpecError as e:
        raise SettingsError(f"registration: {e}") from None


def load_settings(path: Path | None = None, overrides: dict[str, Any] | None = None) -> NodeSettings:
    """Settings from defaults, then ``path`` (.toml or .json), then the environment, then ``overrides``;
    a wrong one raises :class:`~openflame.server.settings.SettingsError` in one line."""
    return NodeSettings.load(path, **(overrides or {}))
