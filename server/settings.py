"""Service settings, in one place: environment variables with the prefix ``VSPLAN_``.

| variable | default | meaning |
|---|---|---|
| ``VSPLAN_HOST`` | ``127.0.0.1`` | address ``vsplan serve`` binds |
| ``VSPLAN_PORT`` | ``8000`` | port |
| ``VSPLAN_WORKERS`` | ``1`` | worker processes (planning is CPU-bound: one per core) |
| ``VSPLAN_TIMEOUT_S`` | ``10`` | time budget of one plan; beyond it 503 ``timeout`` |
| ``VSPLAN_MAX_BODY_BYTES`` | ``1048576`` | larger request bodies get 413 |
| ``VSPLAN_MAX_CONCURRENT_PLANS`` | ``2`` | plans running at once in one worker; others wait |
|   |   | for a slot within the time budget, then get 503 ``overloaded`` |
| ``VSPLAN_HEADER_TIMEOUT_S`` | ``5`` | a request's headers must arrive within this (408) |
| ``VSPLAN_BODY_TIMEOUT_S`` | ``10`` | its body within this after the headers (closed) |
| ``VSPLAN_KEEPALIVE_S`` | ``5`` | an idle keep-alive connection is closed after this |
| ``VSPLAN_RECYCLE_MIB`` | ``1024`` | a worker whose resident memory exceeds this after a |
|   |   | plan finishes its requests and is replaced by a fresh one |
| ``VSPLAN_LOG_LEVEL`` | ``info`` | ``debug``, ``info``, ``warning``, ``error`` |
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from dataclasses import asdict, dataclass, fields

PREFIX = "VSPLAN_"
LOG_LEVELS = ("debug", "info", "warning", "error")


class SettingsError(ValueError):
    """A ``VSPLAN_*`` variable has a value the service cannot use."""


@dataclass(frozen=True)
class Settings:
    host: str = "127.0.0.1"
    port: int = 8000
    workers: int = 1
    timeout_s: float = 10.0
    max_body_bytes: int = 1 << 20
    max_concurrent_plans: int = 2
    header_timeout_s: float = 5.0
    body_timeout_s: float = 10.0
    keepalive_s: float = 5.0
    recycle_mib: float = 1024.0
    log_level: str = "info"

    @classmethod
    def from_env(cls, env: Mapping[str, str] | None = None) -> Settings:
        """Read ``VSPLAN_<FIELD>`` variables (upper case); unset ones keep their default."""
        env = os.environ if env is None else env
        values = {}
        for f in fields(cls):
            key = PREFIX + f.name.upper()
            if key not in env:
                continue
            raw = env[key]
            try:
                values[f.name] = type(getattr(cls, f.name))(raw)
            except ValueError:
                raise SettingsError(f"{key}={raw!r} is not a valid {f.type}") from None
        s = cls(**values)
        s.check()
        return s

    def check(self) -> None:
        if not 0 < self.port < 65536:
            raise SettingsError(f"{PREFIX}PORT must be in 1..65535, got {self.port}")
        if self.workers < 1:
            raise SettingsError(f"{PREFIX}WORKERS must be >= 1, got {self.workers}")
        if not self.timeout_s > 0:
            raise SettingsError(f"{PREFIX}TIMEOUT_S must be positive, got {self.timeout_s}")
        if self.max_body_bytes < 1024:
            raise SettingsError(f"{PREFIX}MAX_BODY_BYTES must be >= 1024")
        if self.max_concurrent_plans < 1:
            raise SettingsError(f"{PREFIX}MAX_CONCURRENT_PLANS must be >= 1")
        for name in ("header_timeout_s", "body_timeout_s", "keepalive_s", "recycle_mib"):
            if not getattr(self, name) > 0:
                raise SettingsError(f"{PREFIX}{name.upper()} must be positive")
        if self.log_level not in LOG_LEVELS:
            raise SettingsError(f"{PREFIX}LOG_LEVEL must be one of {LOG_LEVELS}")

    def to_env(self) -> dict[str, str]:
        """The variables that reproduce these settings (for worker processes)."""
        return {PREFIX + k.upper(): str(v) for k, v in asdict(self).items()}
