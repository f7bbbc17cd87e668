"""``kardan test``: scripted step, stabilisation and sweep tests (issue 5).

::

    kardan test step --axis pitch --loop pos --amplitude 45 [--link L] [--json]
    kardan test stabilise --axis pitch --freq 5 --amplitude 10 [--json]
    kardan test sweep --axis roll --freqs 0.5,1,2,3,4 [--json]
    kardan test run assets/tests/seed.toml [--link L] [--json] [--gains SET.toml]

Angles are degrees (deg/s for ``--loop vel``) unless ``--rad``.  Every run records its
session file and writes ``<session>.metrics.json`` and one PNG per test next to it; the
paths are printed (on stderr with ``--json``, whose stdout is exactly one JSON object).
Exit status: 0 all limits pass, 1 a limit failed (or the run was cancelled), 2 an error,
130 interrupted (Ctrl-C cancels the run, which is recorded as cancelled).
"""

from __future__ import annotations

import argparse
import inspect
import json
import math
import re
import sys

from app.cli import CliError
from app.cli.link_cmd import parse_link_arg
from app.cli.mav_args import add_signing_arg, signing_kwargs


def register(sub) -> None:
    p = sub.add_parser("test", help="run step / stabilise / sweep tests and test files",
                       description="Scripted tests on a gimbal; metrics, pass/fail, session, JSON and PNG.")
    tsub = p.add_subparsers(dest="test_command", metavar="KIND")

    def common(q: argparse.ArgumentParser) -> None:
        q.add_argument("--link", default=None, help="link string (default: sim, or the test file's meta.link)")
        add_signing_arg(q)
        q.add_argument("--seed", type=int, default=0, help="simulator seed (sim link only; default 0)")
        q.add_argument("--json", action="store_true", help="print the metrics as one JSON object on stdout")
        q.add_argument("--log-dir", default=None, help="folder of the session files (default: the data dir)")
        q.add_argument("--no-plot", action="store_true", help="do not write PNG plots")
        q.add_argument("--trate", type=int, default=100, metavar="HZ",
                       help="telemetry rate during the tests (default 100; 50 fits 115200 baud)")
        q.add_argument("--gains", default=None, metavar="SET.toml",
                       help="apply this gain-set file (RAM, each key read back) before the tests, e.g. "
                            "assets/gains/seed-hardware.toml")

    def limits(q: argparse.ArgumentParser) -> None:
        q.add_argument("--max", action="append", default=[], metavar="KEY=VALUE",
                       help="fail when metric KEY exceeds VALUE (repeatable), e.g. rise_time_s=0.3")
        q.add_argument("--min", action="append", default=[], metavar="KEY=VALUE",
                       help="fail when metric KEY is below VALUE (repeatable), e.g. attenuation_db=6")

    q = tsub.add_parser("step", help="a step of joint position, joint velocity or camera attitude")
    q.add_argument("--axis", required=True, type=str.lower, choices=("yaw", "roll", "pitch"))
    q.add_argument("--loop", default="pos", type=str.lower, choices=("pos", "vel", "att"))
    q.add_argument("--amplitude", type=float, default=45.0,
                   help="signed step size, deg (deg/s for vel); default 45")
    q.add_argument("--duration", type=float, default=None, help="record after the step, s (default 3; vel 1.5)")
    q.add_argument("--rad", action="store_true", help="amplitude in rad (rad/s)")
    common(q)
    limits(q)
    q.set_defaults(func=_cmd_step)

    def base_sine(q: argparse.ArgumentParser, func) -> None:
        q.add_argument("--axis", required=True, type=str.lower, choices=("yaw", "roll", "pitch"))
        q.add_argument("--amplitude", type=float, default=10.0, help="base amplitude, deg (default 10)")
        q.add_argument("--duration", type=float, default=3.0,
                       help="measured span per frequency, s (whole periods; default 3)")
        q.add_argument("--rad", action="store_true", help="amplitude in rad")
        common(q)
        limits(q)
        q.set_defaults(func=func)

    q = tsub.add_parser("stabilise", aliases=["stabilize"], help="camera held level against a base sine")
    q.add_argument("--freq", type=float, required=True, help="disturbance frequency, Hz")
    base_sine(q, _cmd_stabilise)

    q = tsub.add_parser("sweep", help="stabilise over a list of frequencies: table and Bode plot")
    q.add_argument("--freqs", required=True, help="comma-separated frequencies, Hz, e.g. 0.5,1,2,3,4")
    base_sine(q, _cmd_sweep)

    q = tsub.add_parser("run", help="run a TOML test file (e.g. assets/tests/seed.toml)")
    q.add_argument("file", help="test definition (.toml)")
    common(q)
    q.set_defaults(func=_cmd_run)
    p.set_defaults(func=lambda args: (p.print_help(), 2)[1])


# -- argument helpers ------------------------------------------------------------------------
def _angle(args) -> float:
    if not math.isfinite(args.amplitude):
        raise CliError("--amplitude must be a finite number")
    return args.amplitude if args.rad else math.radians(args.amplitude)


def _limits(args) -> dict[str, dict[str, float]]:
    out: dict[str, dict[str, float]] = {}
    for kind in ("max", "min"):
        for item in getattr(args, kind, []):
            key, sep, value = item.partition("=")
            try:
                if not sep or not re.fullmatch(r"[a-z_]+", key.strip()):
                    raise ValueError
                out.setdefault(key.strip(), {})[kind] = float(value)
            except ValueError:
                raise CliError(f"--{kind} {item!r}: expected KEY=NUMBER, e.g. rise_time_s=0.3") from None
    return out


def _freqs(text: str) -> tuple[float, ...]:
    try:
        freqs = tuple(float(f) for f in text.split(",") if f.strip())
    except ValueError:
        raise CliError(f"--freqs {text!r}: expected comma-separated numbers, e.g. 0.5,1,2") from None
    if not freqs:
        raise CliError("--freqs: give at least one frequency")
    return freqs


def _spec(**kw):
    from app.core.experiments import TestDefinitionError, TestSpec

    try:
        spec = TestSpec(**kw)
        spec.test_kind.check_runnable(spec)
        return spec
    except TestDefinitionError as exc:
        raise CliError(str(exc)) from None


# -- commands --------------------------------------------------------------------------------
def _cmd_step(args) -> int:
    duration = args.duration if args.duration is not None else (1.5 if args.loop == "vel" else 3.0)
    spec = _spec(kind="step", axis=args.axis, loop=args.loop, amplitude_rad=_angle(args), duration_s=duration,
                 limits=_limits(args))
    return _execute(args, [spec], title=None)


def _cmd_stabilise(args) -> int:
    spec = _spec(kind="stabilise", axis=args.axis, amplitude_rad=_angle(args), freq_hz=args.freq,
                 duration_s=args.duration, limits=_limits(args))
    return _execute(args, [spec], title=None)


def _cmd_sweep(args) -> int:
    spec = _spec(kind="sweep", axis=args.axis, amplitude_rad=_angle(args), freqs_hz=_freqs(args.freqs),
                 duration_s=args.duration, limits=_limits(args))
    return _execute(args, [spec], title=None)


def _cmd_run(args) -> int:
    from app.core.experiments import TestDefinitionError, load_test_file

    try:
        meta, specs = load_test_file(args.file)
    except TestDefinitionError as exc:
        raise CliError(str(exc)) from None
    if args.link is None:
        args.link = meta.get("link", "sim")
    return _execute(args, specs, title=str(args.file), file_meta=meta)


# -- running ---------------------------------------------------------------------------------
class _Bar:
    """A one-line progress bar on stderr, drawn only on a terminal."""

    def __init__(self, stream=None) -> None:
        self.stream = stream or sys.stderr
        self.enabled = bool(getattr(self.stream, "isatty", lambda: False)())
        self._last = -1

    def __call__(self, fraction: float, label: str) -> None:
        if not self.enabled:
            return
        pct = int(fraction * 100)
        if pct == self._last and fraction < 1.0:
            return
        self._last = pct
        filled = int(fraction * 30)
        self.stream.write(f"\r[{'#' * filled}{'.' * (30 - filled)}] {pct:3d}% {label[:40]:<40}")
        self.stream.flush()

    def done(self) -> None:
        if self.enabled and self._last >= 0:
            self.stream.write("\r" + " " * 80 + "\r")
            self.stream.flush()


def _open(args):
    """Open the link and its session recorder (``open_client`` records by itself once it can)."""
    from app.core.links import open_client
    from app.core.recording import start_recording

    link = args.link or "sim"
    kw = {"seed": args.seed}
    params = inspect.signature(open_client).parameters
    if "log_dir" in params:
        kw["log_dir"] = args.log_dir
    kw.update(signing_kwargs(args, link=link))
    client = open_client(link, **kw)
    recorder = getattr(client, "recorder", None)
    own = recorder is None
    if own:
        try:
            recorder = start_recording(client, link=link, log_dir=args.log_dir,
                                       meta={"seed": args.seed} if parse_link_arg(link).traits.simulator else None)
        except BaseException:
            client.close()
            raise
    return client, recorder, own


def wait_job(job, bar) -> None:
    """Wait for a job on its lane, as the CLI does: Ctrl-C cancels it (and waits for the cancel);
    the progress bar is closed whatever happens."""
    try:
        while not job.wait(0.2):
            pass
    except KeyboardInterrupt:
        job.cancel("interrupted (Ctrl-C)")
        job.wait()
    finally:
        bar.done()


def _execute(args, specs, *, title: str | None, file_meta: dict | None = None) -> int:
    from app.core.jobs import JobLane
    from app.core.testrun import start_test_run

    if parse_link_arg(args.link or "sim").traits.replay:
        raise CliError("a recording cannot run tests; measure it again with `kardan replay FILE --headless --analyse`")
    if not 1 <= args.trate <= 100:
        raise CliError(f"--trate must be 1..100 Hz, got {args.trate}")
    gains = _gain_file(args)

    client, recorder, own = _open(args)
    bar = _Bar()
    link = args.link or "sim"
    try:
        if gains is not None:
            _apply_gains(client, gains, args.gains)
        # the run is a job on a lane, as in the window; the CLI waits for it (Ctrl-C cancels it)
        job = start_test_run(JobLane(client), specs, link=link, recorder=recorder, title=title, file_meta=file_meta,
                             telemetry_rate_hz=args.trate, plots=not args.no_plot,
                             on_progress=lambda j: bar(j.fraction, j.label))
        wait_job(job, bar)
    finally:
        if own:
            recorder.close()
        client.close()
        if not own:
            recorder.close()
    if job.state == "failed":
        raise CliError(job.error or "the test run failed")
    outcome = job.result
    doc, results = outcome.doc, outcome.results
    where = sys.stderr if args.json else sys.stdout
    if args.json:
        print(json.dumps(doc, allow_nan=False))
    else:
        _print_table(results)
        n_fail = sum(not r.passed for r in results)
        verdict = "PASS" if outcome.passed else "FAIL"
        print(f"{verdict}: {len(results) - n_fail}/{len(specs)} tests passed"
              + (f" (cancelled: {outcome.cancelled})" if outcome.cancelled else ""))
    for note in outcome.notes:
        print(f"note:    {note}", file=where)
    print(f"session: {outcome.session}", file=where)
    print(f"metrics: {outcome.metrics_file}", file=where)
    for p in outcome.plots:
        print(f"plot:    {p}", file=where)
    if outcome.cancelled:
        return 130 if outcome.cancelled.startswith("interrupted") else 1
    return 0 if outcome.passed else 1


def _gain_file(args):
    """The ``--gains`` set, read and checked before anything is opened (None without it)."""
    path = getattr(args, "gains", None)
    if path is None:
        return None
    from app.core.gains import load_gain_set

    try:
        return load_gain_set(path)
    except ValueError as exc:
        raise CliError(str(exc)) from None


def _apply_gains(client, gains, path) -> None:
    """Write a gain set to RAM and read every key back; CliError naming the key if one differs."""
    from app.core.gains import apply_and_confirm

    try:
        apply_and_confirm(client, gains)
    except ValueError as exc:
        raise CliError(f"--gains {path}: {exc}") from None


def _fmt(v) -> str:
    if isinstance(v, bool):
        return str(v).lower()
    return "nan" if isinstance(v, float) and math.isnan(v) else f"{v:.4g}"


def _print_table(results) -> None:
    for r in results:
        if r.cancelled is not None:
            print(f"CANC  {r.spec.name:<28} cancelled: {r.cancelled}")
            continue
        keys = (*r.spec.test_kind.summary_keys, "limit_cycle")
        shown = "  ".join(f"{k}={_fmt(r.metrics[k])}" for k in keys
                          if k in r.metrics and not isinstance(r.metrics[k], list))
        print(f"{'PASS' if r.passed else 'FAIL'}  {r.spec.name:<28} {shown}")
        for line in r.spec.test_kind.report_lines(r):
            print(f"      {line}")
        for f in r.failures:
            print(f"      limit failed: {f}")
