"""``hold``: wait ``duration_s`` with whatever setpoint holds (a pause between tests)."""

from __future__ import annotations

from app.core.testkinds.base import TestKind, TestResult, TestSpec, register, ticks


class HoldKind(TestKind):
    name = "hold"
    summary = "a pause of duration_s"

    def default_name(self, spec: TestSpec) -> str:
        return f"hold {spec.duration_s:g} s"

    def device_ticks(self, spec: TestSpec) -> int:
        return ticks(spec.duration_s)

    def run(self, engine, spec: TestSpec) -> TestResult:
        t0 = engine.now()
        t1 = engine.wait(ticks(spec.duration_s))
        return TestResult(spec, {"duration_s": spec.duration_s}, [], ticks=(t0, t1))


HOLD = register(HoldKind())
