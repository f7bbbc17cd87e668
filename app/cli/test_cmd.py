"""``kardan test``: scripted step, stabilisation and sweep tests (issue 5).

::

    kardan test step --axis pitch --loop pos --amplitude 45 [--link L] [--json]
    kardan test stabilise --axis pitch --freq 5 --amplitude 10 [--json]
    kardan test sweep --axis roll --freqs 0.5,1,2,3,4 [--json]
    kardan test run assets/tests/seed.toml [--link L] [--json]

Angles are degrees (deg/s for ``--loop vel``) unless ``--rad``.  Every run records its
session file and writes ``<session>.metrics.json`` and one PNG per test next to it; the
paths are printed (on stderr with ``--json``, whose stdout is exactly one JSON object).
Exit status: 0 all limits pass, 1 a limit failed, 2 an error.
"""

from __future__ import annotations

import argparse
import inspect
import json
import math
import re
import sys
from pathlib import Path

from app.cli import CliError


def register(sub) -> None:
    p = sub.add_parser("test", help="run step / stabilise / sweep tests and test files",
                       description="Scripted tests on a gimbal; metrics, pass/fail, session, JSON and PNG.")
    tsub = p.add_subparsers(dest="test_command", metavar="KIND")

    def common(q: argparse.ArgumentParser) -> None:
        q.add_argument("--link", default=None, help="link string (default: sim, or the test file's meta.link)")
        q.add_argument("--seed", type=int, default=0, help="simulator seed (sim link only; default 0)")
        q.add_argument("--json", action="store_true", help="print the metrics as one JSON object on stdout")
        q.add_argument("--log-dir", default=None, help="folder of the session files (default: the data dir)")
        q.add_argument("--no-plot", action="store_true", help="do not write PNG plots")
        q.add_argument("--trate", type=int, default=100, metavar="HZ",
                       help="telemetry rate during the tests (default 100; 50 fits 115200 baud)")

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
        return TestSpec(**kw)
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
    client = open_client(link, **kw)
    recorder = getattr(client, "recorder", None)
    own = recorder is None
    if own:
        try:
            recorder = start_recording(client, link=link, log_dir=args.log_dir,
                                       meta={"seed": args.seed} if link == "sim" else None)
        except BaseException:
            client.close()
            raise
    return client, recorder, own


def _slug(text: str) -> str:
    return re.sub(r"[^a-z0-9]+", "-", text.lower()).strip("-")[:50]


def _execute(args, specs, *, title: str | None, file_meta: dict | None = None) -> int:
    from app.core.experiments import TestEngine, plot_result

    if str(args.link or "").lower().startswith("replay:"):
        raise CliError("a recording cannot run tests; measure it again with `kardan replay FILE --headless --analyse`")
    if not 1 <= args.trate <= 100:
        raise CliError(f"--trate must be 1..100 Hz, got {args.trate}")

    client, recorder, own = _open(args)
    bar = _Bar()
    try:
        engine = TestEngine(client, recorder=recorder, progress=bar, telemetry_rate_hz=args.trate)
        try:
            results = engine.run_all(specs)
        finally:
            engine.close()
            bar.done()
    finally:
        if own:
            recorder.close()
        client.close()
        if not own:
            recorder.close()
    session = Path(recorder.path)
    stem = session.with_suffix("")
    plots: list[str] = []
    if not args.no_plot:
        for i, r in enumerate(results, 1):
            if r.spec.kind == "hold":
                continue
            png = Path(f"{stem}.{i:02d}-{_slug(r.spec.name)}.png")
            plot_result(r, png)
            plots.append(str(png))
    passed = all(r.passed for r in results)
    metrics_path = Path(f"{stem}.metrics.json")
    if title is None and len(results) == 1:
        doc = results[0].as_json()
    else:
        doc = {"file": title, "name": (file_meta or {}).get("name"), "tests": [r.as_json() for r in results]}
    doc.update({"passed": passed, "link": args.link or "sim", "session": str(session),
                "metrics_file": str(metrics_path), "plots": plots})
    if engine.notes:
        doc["notes"] = engine.notes
    metrics_path.write_text(json.dumps(doc, indent=2, allow_nan=False) + "\n", encoding="utf-8")
    where = sys.stderr if args.json else sys.stdout
    if args.json:
        print(json.dumps(doc, allow_nan=False))
    else:
        _print_table(results)
        n_fail = sum(not r.passed for r in results)
        print(f"{'PASS' if passed else 'FAIL'}: {len(results) - n_fail}/{len(results)} tests passed")
    print(f"session: {session}", file=where)
    print(f"metrics: {metrics_path}", file=where)
    for p in plots:
        print(f"plot:    {p}", file=where)
    return 0 if passed else 1


_SHOW = ("rise_time_s", "overshoot_pct", "settling_time_s", "steady_state_error_deg", "steady_state_error_deg_s",
         "residual_peak_deg", "residual_rms_deg", "attenuation_db", "phase_deg", "min_attenuation_db",
         "max_residual_peak_deg")


def _fmt(v) -> str:
    return "nan" if isinstance(v, float) and math.isnan(v) else f"{v:.4g}"


def _print_table(results) -> None:
    for r in results:
        shown = "  ".join(f"{k}={_fmt(r.metrics[k])}" for k in _SHOW
                          if k in r.metrics and not isinstance(r.metrics[k], list))
        print(f"{'PASS' if r.passed else 'FAIL'}  {r.spec.name:<28} {shown}")
        for row in r.rows:
            print(f"      {row['freq_hz']:7.3f} Hz  magnitude {row['magnitude_db']:7.2f} dB  "
                  f"phase {row['phase_deg']:7.1f} deg  residual peak {row['residual_peak_deg']:.3f} deg")
        for f in r.failures:
            print(f"      limit failed: {f}")
