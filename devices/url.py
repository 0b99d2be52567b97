"""Device URLs: how a config says which device to use and how to reach it.

``scheme://host:port/path?key=value`` as in pyserial's ``serial_for_url``; the scheme picks
the implementation (``sim``, ``lsl``, ``ur5+udp``, ``serial``, ``can``...), the rest is the
implementation's to read through the typed accessors below, which name the URL in errors.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TypeVar
from urllib.parse import parse_qsl, urlsplit

from errloop.core.runtime.errors import ConfigError

__all__ = ["DeviceURL", "DeviceURLError"]

T = TypeVar("T")
_MISSING = object()


class DeviceURLError(ConfigError):
    """A device URL that cannot be used; the message names the URL and what was expected."""


@dataclass(frozen=True)
class DeviceURL:
    raw: str
    scheme: str
    host: str = ""
    port: int | None = None
    path: str = ""
    params: dict[str, str] = field(default_factory=dict)

    @classmethod
    def parse(cls, raw: str) -> DeviceURL:
        if not isinstance(raw, str) or "://" not in raw:
            raise DeviceURLError(f"device URL {raw!r}: expected 'scheme://...', e.g. 'sim://'")
        parts = urlsplit(raw)
        if not parts.scheme:
            raise DeviceURLError(f"device URL {raw!r}: missing scheme before '://'")
        try:
            port = parts.port
        except ValueError:
            raise DeviceURLError(f"device URL {raw!r}: the port is not a number 0-65535") from None
        params: dict[str, str] = {}
        for key, value in parse_qsl(parts.query, keep_blank_values=True):
            if key in params:
                raise DeviceURLError(f"device URL {raw!r}: parameter {key!r} given twice")
            params[key] = value
        return cls(
            raw=raw,
            scheme=parts.scheme.lower(),
            host=parts.hostname or "",
            port=port,
            path=parts.path,
            params=params,
        )

    def __str__(self) -> str:
        return self.raw

    def error(self, message: str) -> DeviceURLError:
        return DeviceURLError(f"device URL {self.raw!r}: {message}")

    def param(self, key: str, kind: Callable[[str], T], default: object = _MISSING) -> T:
        """The parameter ``key`` converted by ``kind`` (int, float, str, bool...)."""
        if key not in self.params:
            if default is _MISSING:
                raise self.error(f"missing required parameter {key!r}")
            return default  # type: ignore[return-value]
        text = self.params[key]
        if kind is bool:
            lowered = text.lower()
            if lowered in ("1", "true", "yes", "on"):
                return True  # type: ignore[return-value]
            if lowered in ("0", "false", "no", "off"):
                return False  # type: ignore[return-value]
            raise self.error(f"parameter {key!r}={text!r}: expected true/false")
        try:
            return kind(text)
        except (TypeError, ValueError):
            name = getattr(kind, "__name__", str(kind))
            raise self.error(f"parameter {key!r}={text!r}: expected {name}") from None

    def check_params(self, allowed: set[str] | frozenset[str]) -> None:
        """Reject parameters the implementation does not know (typos fail loudly)."""
        unknown = sorted(set(self.params) - set(allowed))
        if unknown:
            expected = ", ".join(sorted(allowed)) or "none"
            raise self.error(f"unknown parameter(s) {unknown}; expected: {expected}")

    def require_host(self, default_port: int | None = None) -> tuple[str, int]:
        if not self.host:
            raise self.error("expected a host, e.g. '127.0.0.1'")
        port = self.port if self.port is not None else default_port
        if port is None:
            raise self.error("expected a port, e.g. 'HOST:30010'")
        return self.host, port
