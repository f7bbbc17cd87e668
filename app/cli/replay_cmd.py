"""``kardan replay SESSION``: play a recorded session in the main window, or summarise it.

::

    kardan replay SESSION                    # the main window in replay mode (replay:SESSION link)
    kardan replay SESSION --headless [--json] [--analyse]

UART and MAVLink sessions alike (a MAVLink one through the MAVLink client, see
``app/core/replay.py``).  ``--headless`` prints duration, samples recovered and the gaps where
data is missing, frame counts per type (MAVLink: per message type), bad frames and gain
changes, and each problem of a damaged file as one warning line naming it;
``--analyse`` also replays the session through the live decoder and measures every
recorded test again, reporting whether the numbers equal the live ones.
"""

from __future__ import annotations

import json
import math
import os
import sys
from pathlib import Path

from app.cli import CliError


def register(sub) -> None:
    p = sub.add_parser("replay", help="replay a recorded session (window, or --headless summary)",
                       description="Replay a session through the same decoder as a live link.")
    p.add_argument("session", help="session file (.kdlog)")
    p.add_argument("--headless", action="store_true", help="no window: print a summary")
    p.add_argument("--json", action="store_true", help="with --headless: one JSON object on stdout")
    p.add_argument("--analyse", "--analyze", action="store_true",
                   help="with --headless: re-measure the recorded tests from the replay")
    p.add_argument("--speed", type=float, default=1.0, help="window playback speed 0.1..10 (default 1)")
    p.set_defaults(func=run)


def _clean(obj):
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    if isinstance(obj, dict):
        return {k: _clean(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_clean(v) for v in obj]
    return obj


def run(args) -> int:
    from app.core.recording import SessionFormatError

    path = Path(args.session)
    if not path.is_file():
        raise CliError(f"{path}: no such session file")
    if not 0.1 <= args.speed <= 10:
        raise CliError(f"--speed must be within 0.1..10, got {args.speed:g}")
    if not args.headless:
        return _window(path, args.speed)
    from app.core.replay import analyse_session, summarise

    try:
        summary = summarise(path)
        if args.analyse:
            tests = []
            for live, again in analyse_session(path):
                now = again.as_json()
                same = all(now.get(k) == live.get(k) for k in again.metrics)
                tests.append({"name": again.spec.name, "passed": again.passed, "reproduced": same,
                              "metrics": {k: now[k] for k in again.metrics}})
            summary["analysis"] = tests
    except SessionFormatError as exc:
        raise CliError(str(exc)) from None
    for w in summary["warnings"]:  # a damaged file is summarised, and said so
        print(f"kardan: warning: {path}: {w}", file=sys.stderr)
    if args.json:
        print(json.dumps(_clean(summary)))
        return 0
    print(f"session:      {summary['path']}")
    print(f"link:         {summary['link']} ({summary['protocol']}), app {summary['app_version']}")
    print(f"duration:     {summary['duration_s']:.2f} s device time ({summary['wall_duration_s']:.2f} s wall)")
    gaps = summary["gaps"]
    line = f"samples:      {summary['samples']}"
    if gaps:
        line += (f" recovered, {summary['samples_lost']} lost in {len(gaps)} gap(s) "
                 f"({summary['recovered_s']:.2f} s of data): "
                 + ", ".join(f"{g['duration_s']:.2f} s at {g['t_s']:.2f} s" for g in gaps[:5])
                 + (" ..." if len(gaps) > 5 else ""))
    print(line)
    print("frames:       " + ", ".join(f"{k} {v}" for k, v in summary["frames"].items()))
    print(f"bad frames:   {summary['bad_frames']}")
    print(f"gain changes: {summary['gain_changes']}")
    if summary["tests"]:
        print(f"tests:        {len(summary['tests'])}: " + "; ".join(summary["tests"]))
    for t in summary.get("analysis", []):
        print(f"  {'same' if t['reproduced'] else 'DIFFERS'}  {'PASS' if t['passed'] else 'FAIL'}  {t['name']}")
    return 0


def _window(path: Path, speed: float) -> int:
    if (sys.platform.startswith("linux") and not os.environ.get("QT_QPA_PLATFORM")
            and not os.environ.get("DISPLAY") and not os.environ.get("WAYLAND_DISPLAY")):
        raise CliError("no display: run it in a desktop session, under `xvfb-run`, or use --headless")
    try:
        from app.qt.app import run as run_gui
    except ImportError as exc:
        raise CliError(f"the GUI needs PySide6 and pyqtgraph: {exc}") from None
    return run_gui(f"replay:{path}", speed=speed)
