"""Test kinds: one module per kind behind :class:`TestKind`, found through a registry.

Where to add a test kind: write ``app/core/testkinds/<kind>.py`` with a
:class:`TestKind` subclass (``name``, ``validate``, ``device_ticks``, ``run``, and what
applies of ``analyse``, ``plot``, ``overlay``, ``measure_span``), end it with
``register(MyKind())`` and add the module to :data:`BUILTIN` below.  Test files,
``kardan test run``, the replay analysis, the PNG plots, the CLI table and the window's
Tests, Runs and Replay panels then know it.
"""

from __future__ import annotations

import importlib

from app.core.testkinds.base import (
    DEG,
    TICK_S,
    TestDefinitionError,
    TestKind,
    TestResult,
    TestSpec,
    all_kinds,
    axis_index,
    check_limits,
    get_kind,
    kind_names,
    register,
    ticks,
)

#: modules registering the built-in kinds, in the order they are listed
BUILTIN = ("step", "stabilise", "sweep", "hold", "duty_step", "friction", "loop", "hunt")

for _name in BUILTIN:
    importlib.import_module(f"{__name__}.{_name}")

__all__ = ["DEG", "TICK_S", "TestDefinitionError", "TestKind", "TestResult", "TestSpec", "all_kinds",
           "axis_index", "check_limits", "get_kind", "kind_names", "register", "ticks"]
