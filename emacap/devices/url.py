"""Device URLs: ``scheme://host:port/path?key=value``, parsed once for every backend.

The registry (:mod:`emacap.devices.registry`) picks the backend by the scheme;
each backend reads its host, port, path and query options from the same
:class:`DeviceURL`. :attr:`DeviceURL.location` keeps what follows ``://`` as
written (case and slashes), for URLs whose "host" is really a file path
(``replay://Rel/Dir/T1.pos``) or a USB ``VID:PID``.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any
from urllib.parse import parse_qsl, unquote, urlsplit

from ..errors import UsageError
from ..protocols.ema1 import USB_PID, USB_VID

__all__ = ["DeviceURL", "check_url_options", "parse_device_url", "parse_vid_pid"]


@dataclass(frozen=True)
class DeviceURL:
    """A parsed device URL: ``scheme://host:port/path?key=value``."""

    url: str
    scheme: str
    host: str
    port: int | None
    path: str
    query: dict[str, str]
    #: everything between ``://`` and ``?``, percent-decoded, case and slashes kept
    location: str

    def option(self, key: str, default: Any = None, kind: type = str) -> Any:
        """Query option ``key`` converted to ``kind``; a bad value names the option."""
        if key not in self.query:
            return default
        raw = self.query[key]
        try:
            if kind is bool:
                return raw.lower() in ("1", "true", "yes", "on")
            return kind(raw)
        except ValueError:
            raise UsageError(
                f"{self.url}: option {key}={raw!r} is not a valid {kind.__name__}"
            ) from None


def parse_device_url(url: str) -> DeviceURL:
    """Split ``url`` into its parts; a URL without a scheme or with a bad port is a UsageError."""
    if "://" not in url:
        from .registry import BACKENDS  # only for the message; the registry imports this module

        raise UsageError(
            f"device URL {url!r} has no scheme (expected e.g. sim://, tcp://host:7501, "
            f"serial:///dev/ttyUSB0; known: {', '.join(sorted(BACKENDS))})"
        )
    try:
        parts = urlsplit(url)
    except ValueError as e:  # "Invalid IPv6 URL": an unclosed [ in the host
        raise UsageError(f"device URL {url!r}: {e}") from None
    try:
        port = parts.port
    except ValueError:
        raise UsageError(f"device URL {url!r}: bad port") from None
    return DeviceURL(
        url=url,
        scheme=parts.scheme.lower(),
        host=unquote(parts.hostname or ""),
        port=port,
        path=unquote(parts.path),
        query=dict(parse_qsl(parts.query, keep_blank_values=True)),
        location=unquote(url.split("://", 1)[1].split("?", 1)[0]),
    )


def check_url_options(url: str, known: Iterable[str]) -> None:
    """Refuse a query option of ``url`` that is not in ``known``, naming it and the known ones."""
    allowed = list(known)
    unknown = sorted(set(parse_device_url(url).query) - set(allowed))
    if unknown:
        names = ", ".join(allowed) or "none"
        raise UsageError(f"{url}: unknown option {unknown[0]!r} (known: {names})")


def parse_vid_pid(text: str) -> tuple[int, int]:
    """``"1209:0001"`` → ``(0x1209, 0x0001)``; empty text gives the EMA1 default."""
    if not text:
        return USB_VID, USB_PID
    vid, sep, pid = text.partition(":")
    try:
        if not sep:
            raise ValueError
        return int(vid, 16), int(pid, 16)
    except ValueError:
        raise UsageError(f"usb://{text}: expected usb://VID:PID in hex, e.g. usb://1209:0001") \
            from None
