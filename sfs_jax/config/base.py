"""The base of every config section: unknown keys are errors, and a problem is one line."""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict

from ..errors import InputError

__all__ = ["ConfigError", "StrictModel"]


class ConfigError(InputError):
    """A configuration problem, with a one-line message naming the key and the fix."""


class StrictModel(BaseModel):
    """A config section: unknown keys are errors, assignments are validated, and no float key
    takes NaN or ±inf (none of them gives infinity a meaning)."""

    model_config = ConfigDict(extra="forbid", validate_assignment=True, allow_inf_nan=False)
