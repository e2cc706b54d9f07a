"""Base class shared by every settings section: strict, documented, immutable."""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict


class Section(BaseModel):
    """A settings section: unknown keys are refused, values are validated on assignment.

    Every field carries a description with its unit, so that the settings reference in
    docs/settings.md can be generated from the models and never drift.
    """

    model_config = ConfigDict(extra="forbid", frozen=True, validate_default=True)
