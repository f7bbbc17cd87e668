"""Persistent GUI settings (window layout, last link, plot choices) as TOML.

Stored in ``platformdirs.user_config_dir("kardan")/gui.toml``; the environment variable
``KARDAN_CONFIG_DIR`` overrides the folder (tests point it at a temporary one).  A file
that cannot be read is moved aside to ``gui.toml.bad`` (never deleted) and defaults used.
"""

from __future__ import annotations

import logging
import os
import tomllib
from pathlib import Path
from typing import Any

import tomli_w

log = logging.getLogger(__name__)

SCHEMA_VERSION = 1
FILE_NAME = "gui.toml"


def config_dir() -> Path:
    """The folder for Kardan's settings (created on first save)."""
    override = os.environ.get("KARDAN_CONFIG_DIR")
    if override:
        return Path(override)
    import platformdirs

    return Path(platformdirs.user_config_dir("kardan"))


class Settings:
    """A flat-ish dict of plain TOML values with ``get``/``set`` and atomic ``save``.

    Parameters
    ----------
    path : path, optional
        Default ``config_dir() / "gui.toml"``.
    """

    def __init__(self, path: str | Path | None = None) -> None:
        self.path = Path(path) if path is not None else config_dir() / FILE_NAME
        self.data: dict[str, Any] = {}
        self.problem: str | None = None  # why the file could not be used, for the status bar
        self.load()

    def load(self) -> None:
        self.data = {}
        if not self.path.exists():
            return
        try:
            data = tomllib.loads(self.path.read_text(encoding="utf-8"))
            version = data.get("schema_version", SCHEMA_VERSION)
            if version > SCHEMA_VERSION:
                raise ValueError(f"schema_version {version} is newer than this Kardan ({SCHEMA_VERSION})")
        except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError, ValueError, TypeError) as exc:
            bad = self.path.with_name(self.path.name + ".bad")
            try:
                self.path.replace(bad)
                kept = f"; kept as {bad}"
            except OSError:
                kept = ""
            self.problem = f"settings {self.path} unusable ({exc}){kept}; using defaults"
            log.warning(self.problem)
            return
        self.data = data

    def get(self, key: str, default: Any = None) -> Any:
        return self.data.get(key, default)

    def set(self, key: str, value: Any) -> None:
        if value is None:
            self.data.pop(key, None)
        else:
            self.data[key] = value

    def save(self) -> None:
        """Write atomically (a crash mid-write leaves the old file)."""
        self.data["schema_version"] = SCHEMA_VERSION
        self.path.parent.mkdir(parents=True, exist_ok=True)
        tmp = self.path.with_name(self.path.name + ".tmp")
        tmp.write_bytes(tomli_w.dumps(self.data).encode("utf-8"))
        tmp.replace(self.path)
