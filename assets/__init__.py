"""Kardan's data files (parameter presets, test files, gain sets, icons), shipped in the wheel.

The folder stays at the top of the repository; installed, it is the package ``assets``
beside ``app``, ``plant`` and ``protocol``.  Code reads it only through :func:`asset_path`
(``importlib.resources``), never relative to its own source file, so a checkout, an
editable install and a wheel find the same files::

    from assets import asset_path
    asset_path("gimbal.toml")            # the default plant preset
    asset_path("icons", "kardan.svg")
"""

from __future__ import annotations

import atexit
import contextlib
from importlib.resources import as_file, files
from pathlib import Path

_extracted = contextlib.ExitStack()  # files unpacked from a zipped install, removed at exit
atexit.register(_extracted.close)


def asset_path(*parts: str) -> Path:
    """The file or folder ``assets/<parts...>`` on the file system (it may not exist)."""
    resource = files(__name__).joinpath(*parts)
    if isinstance(resource, Path):
        return resource
    return _extracted.enter_context(as_file(resource))  # a zipped install: a temporary copy
