"""One test run, recorded the same way from the CLI (``kardan test run``) and the window.

A run records a session file (the client's own recorder, or a new one started for the
run), leaves the engine's marks in it, and writes beside it ``<session>.metrics.json`` and
one PNG per test (``<session>.NN-<test-name>.png``).  A run cancelled or stopped says so
in the JSON (``"cancelled": reason``, the interrupted test marked cancelled) and in the
session (``test_cancelled`` and ``job_end`` marks).

:func:`start_test_run` runs it as a job on a :class:`app.core.jobs.JobLane` (or a
``Session``'s lane), so the caller is never blocked; the CLI waits for the job.
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from app.core.experiments import TestEngine, plot_result
from app.core.testkinds import TestResult, TestSpec


@dataclass
class RunOutcome:
    """What a run produced: results, the JSON document and the files written."""

    results: list[TestResult]
    doc: dict[str, Any]
    session: Path
    metrics_file: Path
    plots: list[str] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)
    cancelled: str | None = None

    @property
    def passed(self) -> bool:
        return bool(self.results) and all(r.passed for r in self.results) and self.cancelled is None


def slug(text: str) -> str:
    return re.sub(r"[^a-z0-9]+", "-", text.lower()).strip("-")[:50]


def run_tests(client, specs: list[TestSpec], *, link: str, recorder=None, log_dir=None, title: str | None = None,
              file_meta: dict | None = None, progress=None, token=None, telemetry_rate_hz: int = 100,
              plots: bool = True, seed: int | None = None, job=None) -> RunOutcome:
    """Run ``specs`` on ``client`` and write the run's files (see the module docstring).

    ``recorder``: the session recorder to mark (the CLI's client records itself); None
    starts a new session file in ``log_dir`` for the run and closes it at the end.  ``job``
    (a :class:`app.core.jobs.Job`) gets the run's recorder so that its ``job_end`` lands in it.
    """
    from app.core.recording import start_recording

    own = recorder is None
    if own:
        recorder = start_recording(client, link=link, log_dir=log_dir,
                                   meta={"seed": seed} if seed is not None and _on_simulator(link) else None)
    if job is not None:
        job.recorders.append(recorder)
        if own:
            job._mark("job_start", [recorder], tick=client.last_tick)
    engine = TestEngine(client, recorder=recorder, progress=progress, telemetry_rate_hz=telemetry_rate_hz,
                        token=token)
    try:
        results = engine.run_all(specs)
        if job is not None:
            job.end_motion()  # holds at once after a Cancel: writing the PNGs below takes seconds
    finally:
        engine.close()
    session = Path(recorder.path)
    outcome = write_outputs(results, session, link=link, title=title, file_meta=file_meta, plots=plots,
                            notes=engine.notes)
    if own:
        if job is not None:
            job.recorders.remove(recorder)
            job.mark_end([recorder], "cancelled" if outcome.cancelled else "done", reason=outcome.cancelled,
                         error=None, tick=client.last_tick)
        recorder.close()
    return outcome


def write_outputs(results: list[TestResult], session: Path, *, link: str, title: str | None,
                  file_meta: dict | None = None, plots: bool = True, notes: list[str] | None = None) -> RunOutcome:
    """``<session>.metrics.json`` and the PNGs of a finished (or cancelled) run."""
    stem = session.with_suffix("")
    pngs: list[str] = []
    if plots:
        for i, r in enumerate(results, 1):
            if r.cancelled is not None:
                continue
            png = plot_result(r, Path(f"{stem}.{i:02d}-{slug(r.spec.name)}.png"))
            if png is not None:
                pngs.append(str(png))
    cancelled = next((r.cancelled for r in results if r.cancelled is not None), None)
    metrics_path = Path(f"{stem}.metrics.json")
    if title is None and len(results) == 1:
        doc = results[0].as_json()
    else:
        doc = {"file": title, "name": (file_meta or {}).get("name"), "tests": [r.as_json() for r in results]}
    passed = bool(results) and all(r.passed for r in results) and cancelled is None
    doc.update({"passed": passed, "link": link, "session": str(session), "metrics_file": str(metrics_path),
                "plots": pngs})
    if cancelled is not None:
        doc["cancelled"] = cancelled
    if notes:
        doc["notes"] = list(notes)
    metrics_path.write_text(json.dumps(doc, indent=2, allow_nan=False) + "\n", encoding="utf-8")
    return RunOutcome(results, doc, session, metrics_path, pngs, list(notes or []), cancelled)


def _on_simulator(link: str) -> bool:
    from app.core.links import traits_of

    traits = traits_of(link)
    return traits is not None and traits.simulator


def start_test_run(lane, specs: list[TestSpec], *, link: str, on_done=None, on_progress=None, **kwargs):
    """Start :func:`run_tests` as a job on ``lane`` (a :class:`app.core.jobs.JobLane` or a
    ``Session``); returns the :class:`app.core.jobs.Job` (its ``result`` is the
    :class:`RunOutcome`).  Keyword arguments as for :func:`run_tests`."""
    name = kwargs.get("title") or (specs[0].name if len(specs) == 1 else f"{len(specs)} tests")

    def job_fn(client, job):
        return run_tests(client, specs, link=link, progress=job.progress, token=job.token, job=job, **kwargs)

    starter = getattr(lane, "start_job", None) or lane.start
    return starter(f"test run {name}", job_fn, on_done=on_done, on_progress=on_progress)
