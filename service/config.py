"""The service's settings: one typed object read from `PROBEBAKE_*` environment variables."""

from __future__ import annotations

import hashlib
import os
from pathlib import Path
from typing import Annotated, Literal

from pydantic import Field, field_validator
from pydantic_settings import BaseSettings, NoDecode, SettingsConfigDict


class Settings(BaseSettings):
    """Every field is `PROBEBAKE_<NAME>` in the environment (e.g. `PROBEBAKE_MAX_PROBES=100000`).

    tokens: comma-separated bearer tokens, each `tenant:token` or a bare token (its tenant is then a
    hash of it); empty means no authentication and one tenant, `public`.
    warm_workers: start the local worker pool with the service, each worker loading the bake's compiled
    kernels before the first bake (on by default for `probebake serve` and `InProcessServer`; off for a
    bare `create_app`, so short-lived apps start no processes).
    """

    model_config = SettingsConfigDict(env_prefix="PROBEBAKE_", extra="ignore")

    data_dir: Path = Path(".probebake")
    executor: Literal["local", "ray"] = "local"
    ray_address: str | None = None
    workers: int = Field(default_factory=lambda: os.cpu_count() or 1, ge=1)
    warm_workers: bool = False
    tokens: Annotated[dict[str, str], NoDecode] = Field(default_factory=dict)
    max_upload_bytes: int = Field(default=256 * 1024 * 1024, ge=1)
    max_triangles: int = Field(default=5_000_000, ge=1)
    max_probes: int = Field(default=100_000, ge=1)
    max_rays_per_probe: int = Field(default=65_536, ge=1)
    max_concurrent_bakes: int = Field(default=8, ge=1)
    max_sample_points: int = Field(default=100_000, ge=1)
    bake_threads: int = Field(default=4, ge=1)
    sse_ping_seconds: float = Field(default=15.0, gt=0)

    @field_validator("tokens", mode="before")
    @classmethod
    def _parse_tokens(cls, value: object) -> object:
        """token -> tenant, from `tenant:token,token2,...`."""
        if not isinstance(value, str):
            return value
        tokens: dict[str, str] = {}
        for entry in (part.strip() for part in value.split(",")):
            if not entry:
                continue
            tenant, sep, token = entry.partition(":")
            if not sep:
                token = entry
                tenant = "t-" + hashlib.sha256(token.encode()).hexdigest()[:12]
            if not token or not tenant:
                raise ValueError(f"token entry {entry!r} is empty on one side of ':'")
            tokens[token] = tenant
        return tokens
