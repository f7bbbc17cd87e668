"""Running the cases of a sweep: one case, a batch, a plain loop or Dask distributed.

One case is a fresh lock-step simulated gimbal on the ``direct`` link
(``app.core.links.direct``) built from the case's params, the gain set applied and read
back (``app.core.gains.apply_and_confirm``, as ``kardan test run --gains``), the test file
run by ``app.core.experiments.TestEngine`` (the engine ``kardan test run`` uses): the same
metrics and the same pass/fail as ``kardan test run`` on that case's params.

:func:`evaluate` is the evaluation API a tuner calls: a gain set and the varied cases in,
one row (``dict``) per case out.  :func:`run_sweep` runs every gain set over every case on
a Dask cluster (or in process with ``workers=0``), with progress, cancel and failures kept
as rows.
"""

from __future__ import annotations

import math
import time
import traceback
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from app.core.robust.variations import build_case
from app.core.testkinds import TestSpec

#: each Dask task should hold about this much compute
TASK_TARGET_S = 0.2
#: Dask settings of the LocalCluster's workers (also what to give hand-started workers, as
#: ``DASK_DISTRIBUTED__WORKER__PROFILE__ENABLED=False``)
WORKER_CONFIG = {"distributed.worker.profile.enabled": False}
#: device seconds per wall second assumed before anything is measured (one worker, direct link)
ASSUMED_RATE = 100.0


@dataclass(frozen=True)
class CaseJob:
    """What a worker needs to run one case (picklable)."""

    index: int
    gain_set: str
    gains: dict | None            # GainKey -> Gain, None = the firmware's own (factory) gains
    case: dict[str, float]


def run_case(specs: list[TestSpec], base_params, job: CaseJob, *, seed: int = 0) -> dict[str, Any]:
    """One case as a table row: ``case``, ``gain_set``, the varied values, every scalar metric
    as ``<test name>.<metric>``, ``<test name>.passed``, ``passed``, ``error`` (None), and
    ``sim_s`` / ``wall_s``.  Raises what the case raises (:func:`run_batch` catches it)."""
    from app.core.experiments import TestEngine
    from app.core.gains import apply_and_confirm
    from app.core.links.direct import DirectClient

    t0 = time.perf_counter()
    setup = build_case(base_params, specs, job.case)
    client = DirectClient(setup.params, seed=seed, noise_scale=setup.noise_scale)
    try:
        # what `kardan test run` sends before its tests: the session recorder's PING and gain
        # read-out (app.core.recording.start_recording), then --gains; the same device ticks
        # pass, so the case's numbers equal that run's (tests/app/core/test_robust.py)
        client.ping()
        client.get_all_gains()
        if job.gains is not None:
            apply_and_confirm(client, job.gains)
        engine = TestEngine(client)
        results = []
        try:
            for spec in setup.specs:
                # $TRUTH only for the kinds whose analysis reads it (the others' metrics do not
                # depend on it, and it is a fifth of a tick's cost)
                client.device.truth_enabled = spec.test_kind.uses_truth
                results.extend(engine.run_all([spec]))
        finally:
            engine.close()
        sim_s = client.device.t_s
    finally:
        client.close()
    row = _head(job)
    for r in results:
        for key, value in r.metrics.items():
            if isinstance(value, bool):
                row[f"{r.spec.name}.{key}"] = float(value)
            elif isinstance(value, (int, float)):
                row[f"{r.spec.name}.{key}"] = float(value)
        row[f"{r.spec.name}.passed"] = r.passed
    row["passed"] = bool(results) and all(r.passed for r in results)
    row["error"] = None
    row["sim_s"] = sim_s
    row["wall_s"] = time.perf_counter() - t0
    return row


def _head(job: CaseJob) -> dict[str, Any]:
    return {"case": job.index, "gain_set": job.gain_set, **{k: float(v) for k, v in job.case.items()}}


def run_batch(spec_dicts: list[dict], base_params, jobs: list[CaseJob], seed: int) -> list[dict[str, Any]]:
    """Several cases in one task; a case that raises becomes a row with ``error`` set (its
    parameters kept) and the batch goes on."""
    specs = [TestSpec.from_dict(d) for d in spec_dicts]
    rows = []
    for job in jobs:
        try:
            rows.append(run_case(specs, base_params, job, seed=seed))
        except Exception as exc:  # reported with the case's parameters; the sweep goes on
            rows.append(_failed(job, exc))
    return rows


def _failed(job: CaseJob, exc: BaseException) -> dict[str, Any]:
    row = _head(job)
    row.update(passed=False, error=f"{type(exc).__name__}: {exc}",
               traceback="".join(traceback.format_exception(exc))[-2000:])
    return row


def evaluate(gains: dict | None, cases: list[dict[str, float]], *, specs: list[TestSpec], base_params,
             seed: int = 0, gain_set: str = "gains", runner: SweepRunner | None = None) -> list[dict[str, Any]]:
    """The sweep's evaluation API (for a tuner): ``gains`` (GainKey -> Gain; None = factory)
    over ``cases`` (name -> value dicts, e.g. from ``grid_cases``), one row per case in the
    order of ``cases``.  ``runner`` reuses a running :class:`SweepRunner` (a Dask cluster
    kept between candidates); without it the cases run in this process."""
    jobs = [CaseJob(i, gain_set, gains, dict(c)) for i, c in enumerate(cases)]
    if runner is None:
        return run_batch([s.as_dict() for s in specs], base_params, jobs, seed)
    return runner.run(specs, base_params, jobs, seed).rows


@dataclass
class SweepOutcome:
    rows: list[dict[str, Any]]
    total: int
    cancelled: str | None = None
    wall_s: float = 0.0
    workers: int = 0
    batch: int = 1
    failures: list[dict[str, Any]] = field(default_factory=list)


def batch_size(specs: list[TestSpec], n_jobs: int, workers: int) -> int:
    """Cases per task: at least ``TASK_TARGET_S`` of compute, but enough tasks to keep every
    worker busy (four per worker where the cases allow it)."""
    case_s = max(1e-3, sum(s.device_ticks() for s in specs) * 0.01 / ASSUMED_RATE)
    by_cost = max(1, math.ceil(TASK_TARGET_S / case_s))
    by_balance = max(1, n_jobs // max(1, 4 * max(1, workers)))
    return max(1, min(by_cost, by_balance)) if by_cost > 1 else 1


class SweepRunner:
    """Runs case jobs: in process (``workers=0``), on a ``LocalCluster`` of ``workers``
    single-threaded worker processes (None: one per core), or on ``scheduler`` (an address
    ``tcp://HOST:PORT`` of an existing cluster).  Use as a context manager."""

    def __init__(self, *, workers: int | None = None, scheduler: str | None = None) -> None:
        self.workers = workers
        self.scheduler = scheduler
        self.client = None
        self.cluster = None

    def __enter__(self) -> SweepRunner:
        if self.scheduler is None and self.workers == 0:
            return self
        import logging

        from dask.distributed import Client, LocalCluster

        logging.getLogger("distributed").setLevel(logging.ERROR)
        if self.scheduler is not None:
            self.client = Client(self.scheduler, timeout="10s")
        else:
            import os

            # dashboard on any free port: no clash with another cluster on this machine
            import dask

            n = self.workers or os.cpu_count() or 1
            # no statistical profiler in the workers: it samples the case's deep Python stack
            # every 10 ms for a dashboard nobody looks at here
            with dask.config.set(WORKER_CONFIG):
                self.cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True,
                                            dashboard_address=":0", silence_logs=logging.CRITICAL)
            self.client = Client(self.cluster)
        return self

    def __exit__(self, *exc) -> None:
        if self.client is not None:
            self.client.close()
        if self.cluster is not None:
            self.cluster.close()

    def warm_up(self) -> None:
        """Load the simulator's compiled kernels and the test kinds on every worker at once
        (a worker's first case otherwise pays it: about a second)."""
        if self.client is None:
            warm_worker()
        else:
            self.client.run(warm_worker)

    @property
    def n_workers(self) -> int:
        if self.client is None:
            return 0
        return max(1, len(self.client.scheduler_info().get("workers", {})))

    def run(self, specs: list[TestSpec], base_params, jobs: list[CaseJob], seed: int, *,
            progress: Callable[[int, int, int], None] | None = None) -> SweepOutcome:
        """Every job; rows sorted by gain set order then case.  Ctrl-C (KeyboardInterrupt)
        cancels what is not done and returns what finished (``cancelled`` set)."""
        t0 = time.perf_counter()
        spec_dicts = [s.as_dict() for s in specs]
        size = batch_size(specs, len(jobs), self.n_workers)
        batches = [jobs[i:i + size] for i in range(0, len(jobs), size)]
        rows: list[dict[str, Any]] = []
        cancelled = None
        failures = 0

        def take(batch_rows):
            nonlocal failures
            rows.extend(batch_rows)
            failures += sum(1 for r in batch_rows if r.get("error"))
            if progress:
                progress(len(rows), len(jobs), failures)

        try:
            if self.client is None:
                for b in batches:
                    try:
                        batch_rows = run_batch(spec_dicts, base_params, b, seed)
                    except Exception as exc:  # the batch itself failed (as a failed task below)
                        batch_rows = [_failed(job, exc) for job in b]
                    take(batch_rows)
            else:
                from dask.distributed import as_completed

                c = self.client
                # unique keys (hash=False): a run right after another would otherwise scatter the
                # same key while the previous run's release of it is still on its way ("lost
                # dependencies")
                specs_f = c.scatter(spec_dicts, broadcast=True, hash=False)
                params_f = c.scatter(base_params, broadcast=True, hash=False)
                futures = {c.submit(run_batch, specs_f, params_f, b, seed, pure=False): b for b in batches}
                try:
                    for fut in as_completed(list(futures)):
                        try:
                            batch_rows = fut.result()
                        except Exception as exc:  # the task itself failed (a worker lost ...): its cases
                            batch_rows = [_failed(job, exc) for job in futures[fut]]
                        take(batch_rows)
                except BaseException:
                    c.cancel(list(futures))
                    raise
        except KeyboardInterrupt:
            cancelled = "interrupted (Ctrl-C)"
        order = {name: i for i, name in enumerate(dict.fromkeys(j.gain_set for j in jobs))}
        rows.sort(key=lambda r: (order.get(r["gain_set"], 0), r["case"]))
        return SweepOutcome(rows, len(jobs), cancelled, time.perf_counter() - t0, self.n_workers, size,
                            [r for r in rows if r.get("error")])


def warm_worker() -> None:
    """A few ticks of a direct-link gimbal and the test kinds imported (see ``SweepRunner.warm_up``)."""
    import app.core.experiments  # noqa: F401  (the test kinds, numpy analysis)
    from app.core.links.direct import DirectClient

    client = DirectClient()
    client.ping()
    client.wait_ticks(2)
    client.close()


def sweep_jobs(gain_sets: list[tuple[str, dict | None]], cases: list[dict[str, float]]) -> list[CaseJob]:
    """One job per (gain set, case); case indices restart for each gain set."""
    return [CaseJob(i, name, gains, dict(c)) for name, gains in gain_sets for i, c in enumerate(cases)]
