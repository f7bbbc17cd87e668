"""Analysis of recorded sessions from ordinary use (no scripted test needed).

One module per analysis, all pure numpy/scipy functions of arrays:

* :mod:`.signals` - a session (UART ``.kdlog`` or MAVLink, through
  :mod:`app.core.recording`'s public reader) on a uniform time grid; "at rest" masks;
* :mod:`.deconvolution` - closed-loop step response by ridge-regularised least squares
  over sliding windows; rise, overshoot, settling, peak time (``app.core.metrics``);
* :mod:`.spectra` - Welch PSDs of gyro rate, encoder rate and duty per axis, at rest and
  moving, their peaks; spectrogram;
* :mod:`.buzz` - duty sign flips, RMS duty and joint peak-to-peak at rest; also as
  extra step-test metrics (:func:`.buzz.step_buzz_metrics`);
* :mod:`.report` - :func:`analyse` / :func:`analyse_session` and the JSON document;
* :mod:`.plots` - the PNGs.

``docs/analysis.md`` describes the method and its limits.
"""

from app.core.analysis.report import Analysis, AnalysisError, analyse, analyse_session
from app.core.analysis.signals import SessionSignals, load_signals

__all__ = ["Analysis", "AnalysisError", "SessionSignals", "analyse", "analyse_session", "load_signals"]
