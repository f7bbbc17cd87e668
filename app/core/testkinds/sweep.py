"""``sweep``: ``stabilise`` over a list of frequencies -> rows (frequency, magnitude dB,
phase deg) and a Bode plot.  Each frequency is recorded as a ``stabilise`` test named
``<sweep> <f> Hz``; the sweep's own verdict is a ``sweep_end`` mark."""

from __future__ import annotations

from app.core.testkinds.base import TestDefinitionError, TestKind, TestResult, TestSpec, check_limits, register
from app.core.testkinds.stabilise import (
    DEG,
    MAX_FREQ_HZ,
    THETA_EMA_WEIGHT,
    check_base_amplitude,
    sine_ticks,
    stabilise_once,
)

ROW_KEYS = ("freq_hz", "magnitude_db", "phase_deg", "attenuation_db", "residual_peak_deg", "residual_rms_deg",
            "base_amplitude_deg", "camera_amplitude_deg")
#: the same measured from the simulator's truth, in rows where it was present
TRUE_ROW_KEYS = ("true_magnitude_db", "true_phase_deg", "true_attenuation_db", "true_residual_peak_deg",
                 "true_base_amplitude_deg", "true_camera_amplitude_deg")


def combine_sweep(spec: TestSpec, parts: list[TestResult]) -> TestResult:
    """One sweep result from its per-frequency stabilise results (rows sorted by frequency)."""
    rows = sorted(({k: p.metrics[k] for k in (*ROW_KEYS, *TRUE_ROW_KEYS) if k in p.metrics} for p in parts),
                  key=lambda r: r["freq_hz"])
    metrics = {
        "freqs_hz": [r["freq_hz"] for r in rows],
        "magnitude_db": [r["magnitude_db"] for r in rows],
        "phase_deg": [r["phase_deg"] for r in rows],
        "min_attenuation_db": min(r["attenuation_db"] for r in rows),
        "max_residual_peak_deg": max(r["residual_peak_deg"] for r in rows),
    }
    if all("true_attenuation_db" in r for r in rows):
        metrics.update({"true_magnitude_db": [r["true_magnitude_db"] for r in rows],
                        "true_min_attenuation_db": min(r["true_attenuation_db"] for r in rows),
                        "true_max_residual_peak_deg": max(r["true_residual_peak_deg"] for r in rows)})
    failures = check_limits(metrics, spec.limits)
    return TestResult(spec, metrics, failures, {}, rows, ticks=(parts[0].ticks[0], parts[-1].ticks[1]))


class SweepKind(TestKind):
    name = "sweep"
    uses_truth = True  # true_* metrics (analyse_stabilise)
    summary = "stabilise over a list of frequencies: table and Bode plot"
    required = (("amplitude_deg", "amplitude_rad"), ("freqs_hz",))
    summary_keys = ("min_attenuation_db", "max_residual_peak_deg", "true_min_attenuation_db")
    param_keys = {"theta_ema": THETA_EMA_WEIGHT}

    def validate(self, spec: TestSpec) -> None:
        check_base_amplitude(spec)
        if not spec.freqs_hz or any(not 0 < f <= MAX_FREQ_HZ for f in spec.freqs_hz):
            raise TestDefinitionError("a sweep needs frequencies within 0..10 Hz")

    def default_name(self, spec: TestSpec) -> str:
        return f"sweep {spec.axis} {abs(spec.amplitude_rad) * DEG:g} deg"

    def device_ticks(self, spec: TestSpec) -> int:
        return sum(sine_ticks(spec, f) for f in spec.freqs_hz)

    def run(self, engine, spec: TestSpec) -> TestResult:
        parts = [stabilise_once(engine, spec, f) for f in spec.freqs_hz]
        result = combine_sweep(spec, parts)
        engine.mark("sweep_end", spec, metrics=result.as_json())
        return result

    def plot(self, result: TestResult, fig) -> bool:
        ax1, ax2 = fig.subplots(2, 1, sharex=True)
        f = [r["freq_hz"] for r in result.rows]
        ax1.semilogx(f, [r["magnitude_db"] for r in result.rows], "o-")
        ax1.set_ylabel("magnitude camera/base [dB]")
        ax1.grid(True, which="both")
        ax2.semilogx(f, [r["phase_deg"] for r in result.rows], "o-")
        ax2.set_ylabel("phase [deg]")
        ax2.set_xlabel("frequency [Hz]")
        ax2.set_xticks(f, [f"{x:g}" for x in f])  # the tested frequencies, not 2x10^0
        ax2.minorticks_off()
        ax2.grid(True, which="both")
        ax1.set_title(result.spec.name + ("" if result.passed else "  (FAIL)"))
        return True

    def report_lines(self, result: TestResult) -> list[str]:
        return [f"{row['freq_hz']:7.3f} Hz  magnitude {row['magnitude_db']:7.2f} dB  "
                f"phase {row['phase_deg']:7.1f} deg  residual peak {row['residual_peak_deg']:.3f} deg"
                for row in result.rows]


SWEEP = register(SweepKind())
