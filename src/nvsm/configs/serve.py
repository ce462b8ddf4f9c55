"""Where ``nvsm serve`` listens and what it accepts (:class:`ServeConfig`; torch-free, as every
module of :mod:`nvsm.configs`).

:class:`ServeConfig` is also importable from :mod:`nvsm.app`, which serves the page.
"""

from __future__ import annotations

from dataclasses import dataclass

from nvsm.settings import setting, validate

__all__ = ["ServeConfig"]


@dataclass
class ServeConfig:
    """Where ``nvsm serve`` listens and what it accepts."""

    host: str = setting("127.0.0.1", "address to listen on (0.0.0.0: every network)", section="server")
    port: int = setting(8000, "port to listen on (0: any free one)", section="server", low=0, high=65535)
    max_upload_mb: float = setting(20.0, "largest upload accepted, megabytes", section="server", low=0, low_open=True)
    max_pixels: int = setting(50_000_000, "largest photo accepted, pixels (width x height)", section="server", low=1)

    def __post_init__(self) -> None:
        validate(self)
