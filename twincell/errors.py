"""One error hierarchy for the whole project.

Each error builds its own message: what was expected, what came, and what to do. The CLI catches
``TwincellError`` and prints ``str(error)`` as one line with a non-zero exit code; anything else is a bug.
Every package may import this leaf module.
"""

from __future__ import annotations

from collections.abc import Iterable


class TwincellError(Exception):
    """Base of every error twincell raises on purpose."""


class UnknownNameError(TwincellError, ValueError):
    """A task, obstacle, motion or other name that is not one of the valid choices."""

    def __init__(self, kind: str, name: str, valid: Iterable[str]) -> None:
        self.kind, self.name, self.valid = kind, name, tuple(valid)
        super().__init__(f"unknown {kind} {name!r}; valid {kind}s: {', '.join(self.valid)}")


class ConfigError(TwincellError, ValueError):
    """A configuration value out of range, of the wrong type, or an unknown key."""


class DependencyNotInstalled(TwincellError, ImportError):
    """An optional heavy dependency or system library is missing; the message says how to install it."""


class RenderingUnavailable(DependencyNotInstalled):
    """An image was asked for but no Vulkan device (GPU or lavapipe) is available."""


def check_keys(cls, data: dict, what: str) -> None:
    """Strict merging of a config dict into a dataclass: an unknown key is an error, not ignored."""
    from dataclasses import fields

    known = {f.name for f in fields(cls)}
    unknown = sorted(set(data) - known)
    if unknown:
        raise ConfigError(f"unknown {what} config keys {unknown}; valid keys: {sorted(known)}")
