"""Settings: pydantic models, TOML profiles in settings/, environment overrides.

Precedence, lowest to highest: the models' defaults, ``settings/defaults.toml``, the
chosen profile (a name in ``settings/`` or a path), then environment variables
``ROOFLANDER_<SECTION>__<KEY>`` (for example ``ROOFLANDER_GUIDANCE__SWITCH_DISTANCE_M=5``).
A bad value is refused with a :class:`SettingsError` that names the key, the value and
what is allowed.
"""

from __future__ import annotations

import os
import tomllib
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from pydantic import Field, ValidationError
from pydantic_settings import BaseSettings, PydanticBaseSettingsSource, SettingsConfigDict

from app.airframe import AirframeSettings
from app.camera.config import CameraSettings
from app.estimator.config import EstimatorSettings
from app.flightlog.config import FlightLogSettings
from app.guidance.config import GuidanceSettings, MissionSettings
from app.phone_link.config import PhoneLinkSettings
from app.settings_base import Section
from app.vehicle.config import VehicleSettings

SETTINGS_DIR_ENV = "ROOFLANDER_SETTINGS_DIR"
REPO_SETTINGS_DIR = Path(__file__).resolve().parent.parent / "settings"


class LogSettings(Section):
    """Logging and flight-log output."""

    level: str = Field("info", pattern="^(debug|info|warning|error)$", description="Log level.")
    json_logs: bool | None = Field(
        None, description="JSON lines (true), readable console (false), or by terminal (unset)."
    )
    dir: str = Field("flightlogs", description="Directory for flight logs and reports.")


class Settings(BaseSettings):
    """All of rooflander's settings. Every tunable lives here, none in code."""

    model_config = SettingsConfigDict(
        env_prefix="ROOFLANDER_",
        env_nested_delimiter="__",
        extra="forbid",
        frozen=True,
    )

    profile: str = Field("defaults", description="Name of the profile these settings came from.")
    airframe: AirframeSettings = Field(default_factory=AirframeSettings)
    vehicle: VehicleSettings = Field(default_factory=VehicleSettings)
    estimator: EstimatorSettings = Field(default_factory=EstimatorSettings)
    guidance: GuidanceSettings = Field(default_factory=GuidanceSettings)
    mission: MissionSettings = Field(default_factory=MissionSettings)
    camera: CameraSettings = Field(default_factory=CameraSettings)
    phone_link: PhoneLinkSettings = Field(default_factory=PhoneLinkSettings)
    log: LogSettings = Field(default_factory=LogSettings)
    flightlog: FlightLogSettings = Field(default_factory=FlightLogSettings)

    @classmethod
    def settings_customise_sources(
        cls,
        settings_cls: type[BaseSettings],
        init_settings: PydanticBaseSettingsSource,
        env_settings: PydanticBaseSettingsSource,
        dotenv_settings: PydanticBaseSettingsSource,
        file_secret_settings: PydanticBaseSettingsSource,
    ) -> tuple[PydanticBaseSettingsSource, ...]:
        # Environment variables override the TOML profile passed as init arguments.
        return (env_settings, init_settings)


class SettingsError(ValueError):
    """A settings file or override was refused; the message says which key and why."""


def settings_dir() -> Path:
    """Directory holding the TOML profiles."""
    return Path(os.environ.get(SETTINGS_DIR_ENV, REPO_SETTINGS_DIR))


def available_profiles() -> list[str]:
    """Profile names found in the settings directory."""
    return sorted(p.stem for p in settings_dir().glob("*.toml"))


def _deep_merge(base: dict[str, Any], over: Mapping[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for key, value in over.items():
        if isinstance(value, Mapping) and isinstance(out.get(key), dict):
            out[key] = _deep_merge(out[key], value)
        else:
            out[key] = value
    return out


def _read_toml(path: Path) -> dict[str, Any]:
    try:
        with path.open("rb") as f:
            return tomllib.load(f)
    except FileNotFoundError as exc:
        raise SettingsError(f"settings file not found: {path}") from exc
    except tomllib.TOMLDecodeError as exc:
        raise SettingsError(f"settings file {path} is not valid TOML: {exc}") from exc


def resolve_profile(profile: str | Path) -> Path:
    """A profile name (``sim``) or a path to a TOML file."""
    path = Path(profile)
    if path.suffix == ".toml" or len(path.parts) > 1:
        return path
    candidate = settings_dir() / f"{profile}.toml"
    if not candidate.exists():
        raise SettingsError(
            f"unknown settings profile {str(profile)!r}; "
            f"available: {', '.join(available_profiles())} (or give a path to a .toml file)"
        )
    return candidate


def format_validation_error(exc: ValidationError, source: str) -> str:
    """One line per refused key: ``key = value: what is allowed``."""
    lines = [f"invalid settings ({source}):"]
    for err in exc.errors():
        key = ".".join(str(p) for p in err["loc"])
        value = err.get("input")
        shown = "(missing)" if err["type"] == "missing" else repr(value)
        if err["type"] == "extra_forbidden":
            lines.append(f"  {key} = {shown}: unknown key")
        else:
            lines.append(f"  {key} = {shown}: {err['msg']}")
    return "\n".join(lines)


def load_settings(
    profile: str | Path | None = None,
    overrides: Mapping[str, Any] | None = None,
) -> Settings:
    """Load defaults.toml, then ``profile``, then ``overrides``, then the environment."""
    data: dict[str, Any] = {}
    defaults = settings_dir() / "defaults.toml"
    if defaults.exists():
        data = _read_toml(defaults)
    name = "defaults"
    source = str(defaults)
    if profile is not None:
        path = resolve_profile(profile)
        data = _deep_merge(data, _read_toml(path))
        name = path.stem
        source = str(path)
    if overrides:
        data = _deep_merge(data, overrides)
    data.setdefault("profile", name)
    env_keys = sorted(k for k in os.environ if k.startswith("ROOFLANDER_") and "__" in k)
    if env_keys:
        source += " with environment overrides " + ", ".join(env_keys)
    try:
        return Settings(**data)
    except ValidationError as exc:
        raise SettingsError(format_validation_error(exc, source)) from None
