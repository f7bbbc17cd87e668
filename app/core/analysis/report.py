"""One analysis of a session (or a span): step response, spectra and buzz per axis, as JSON."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

from app.core.analysis.buzz import MIN_RUN_S, axis_buzz
from app.core.analysis.deconvolution import METHOD, DeconvolutionOptions, StepEstimate, estimate_step_response
from app.core.analysis.signals import AXES, REST_AFTER_S, AnalysisError, SessionSignals, load_signals
from app.core.analysis.spectra import REGIMES, Spectrum, SpectrumOptions, axis_spectra

LOOPS = ("pos", "vel")  # quantities: SessionSignals.reference_pair


@dataclass
class AxisAnalysis:
    axis: str
    step: StepEstimate
    spectra: dict[str, dict[str, Spectrum]]
    buzz: dict


@dataclass
class Analysis:
    """Everything :func:`analyse` measured; :meth:`as_json` is the ``--json`` document."""

    signals: SessionSignals
    loop: str
    axes: dict[str, AxisAnalysis]
    step_options: DeconvolutionOptions
    spectrum_options: SpectrumOptions
    span_s: tuple[float, float]
    plots: list[str] = field(default_factory=list)

    def as_json(self) -> dict:
        sig = self.signals
        so = self.spectrum_options
        doc = {
            "session": sig.path,
            "protocol": sig.protocol,
            "loop": self.loop,
            "reference": "{} -> {}".format(*self.signals.reference_pair(self.loop)),
            "span_s": [round(self.span_s[0], 4), round(self.span_s[1], 4)],
            "duration_s": round(sig.duration_s, 4),
            "fs_hz": sig.fs_hz,
            "samples": len(sig),
            "filled_samples": sig.filled,
            "warnings": list(sig.warnings),
            "methods": {
                "step_response": METHOD,
                "spectra": so.as_json(sig.fs_hz),
                "rest": f"reference unchanged for at least {REST_AFTER_S:g} s",
                "buzz_min_run_s": MIN_RUN_S,
            },
            "axes": {},
            "plots": list(self.plots),
        }
        for name, a in self.axes.items():
            doc["axes"][name] = {
                "step_response": a.step.as_json(),
                "spectra": {q: {reg: s.as_json(so.n_peaks) for reg, s in by.items()} for q, by in a.spectra.items()},
                "buzz": dict(a.buzz),
            }
        return _clean(doc)


def _clean(obj):
    """NaN / inf -> None so the document is strict JSON."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: _clean(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_clean(v) for v in obj]
    return obj


def analyse(sig: SessionSignals, *, axes: tuple[str, ...] = AXES, loop: str = "pos",
            t_from_s: float | None = None, t_to_s: float | None = None,
            step_options: DeconvolutionOptions | None = None,
            spectrum_options: SpectrumOptions | None = None) -> Analysis:
    """Analyse the span ``[t_from_s, t_to_s]`` (device seconds; None = the ends) of ``sig``.

    Raises
    ------
    AnalysisError
        Unknown axis or loop, or an empty / too short span.
    """
    if loop not in LOOPS:
        raise AnalysisError(f"loop {loop!r}: use one of {', '.join(LOOPS)}")
    for a in axes:
        if a not in AXES:
            raise AnalysisError(f"axis {a!r}: use yaw, roll or pitch")
    span = sig.span(t_from_s, t_to_s)
    if len(span) < 16:
        end = sig.duration_s
        lo = 0.0 if t_from_s is None else t_from_s
        hi = end if t_to_s is None else t_to_s
        raise AnalysisError(f"span {lo:g}..{hi:g} s holds {len(span)} samples (the session has 0..{end:.2f} s); "
                            "give a longer span")
    so = step_options or DeconvolutionOptions.for_loop(loop)
    po = spectrum_options or SpectrumOptions()
    ref_q, y_q = span.reference_pair(loop)
    out: dict[str, AxisAnalysis] = {}
    for a in axes:
        ref = span.axis(ref_q, a)
        est = estimate_step_response(ref, span.axis(y_q, a), span.fs_hz, so, t0_s=float(span.t_s[0]))
        if not (ref == ref).any():
            est.notes.append(f"no {ref_q} in this session (no reference recorded)")
        out[a] = AxisAnalysis(a, est, axis_spectra(span, a, po), axis_buzz(span, a))
    return Analysis(span, loop, out, so, po, (float(span.t_s[0]), float(span.t_s[-1])))


def analyse_session(path: str | Path, **kw) -> Analysis:
    """:func:`analyse` of a session file (``.kdlog``, or the ``.tlog`` beside one)."""
    return analyse(load_signals(path), **kw)


__all__ = ["REGIMES", "Analysis", "AnalysisError", "AxisAnalysis", "analyse", "analyse_session"]
