"""The recipe's one error for a bad config: it names the field."""

from __future__ import annotations


class ConfigError(ValueError):
    """A config field is invalid; the message names the field."""


def require(ok: bool, field_name: str, message: str) -> None:
    """Raise :class:`ConfigError` ``"<field_name>: <message>"`` unless ``ok``."""
    if not ok:
        raise ConfigError(f"{field_name}: {message}")
