"""``kardan analyse SESSION``: step response, spectra and buzz from a recorded session.

::

    kardan analyse SESSION [--axis yaw|roll|pitch ...] [--loop pos|vel] [--from S] [--to S]
                   [--json] [--plot PNG]

SESSION is a ``.kdlog`` (UART or MAVLink) or the MAVLink ``.tlog`` beside one.  Without
``--json`` a table per axis; with it one JSON object on stdout holding every number.
``--plot out.png`` writes ``out.png`` (step response with its spread band),
``out-spectra.png`` and ``out-spectrogram.png``.  The method: ``docs/analysis.md``.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

from app.cli import CliError

AXES = ("yaw", "roll", "pitch")


def register(sub) -> None:
    p = sub.add_parser("analyse", aliases=["analyze"],
                       help="step response, spectra and buzz of a recorded session (no test needed)",
                       description="Analyse a recorded session: closed-loop step response estimated from "
                                   "ordinary setpoint changes, Welch spectra at rest and moving, buzz at rest.")
    p.add_argument("session", help="session file (.kdlog, or the MAVLink .tlog beside it)")
    p.add_argument("--axis", action="append", type=str.lower, choices=AXES, default=None,
                   help="axis to analyse (repeatable; default all three)")
    p.add_argument("--loop", default="pos", type=str.lower, choices=("pos", "vel"),
                   help="pos (default): theta_ref -> theta, on a MAVLink session the commanded -> "
                        "estimated camera attitude; vel: omega_ref -> omega")
    p.add_argument("--from", dest="t_from", type=float, default=None, metavar="S",
                   help="start of the span, device seconds from the first sample")
    p.add_argument("--to", dest="t_to", type=float, default=None, metavar="S", help="end of the span, s")
    p.add_argument("--json", action="store_true", help="one JSON object on stdout")
    p.add_argument("--plot", default=None, metavar="PNG", help="write PNG plots (PNG, PNG-spectra, PNG-spectrogram)")
    p.set_defaults(func=run)


def run(args) -> int:
    from app.core.analysis import AnalysisError, analyse_session
    from app.core.recording import SessionFormatError

    path = Path(args.session)
    if not path.is_file():
        raise CliError(f"{path}: no such session file")
    for flag, v in (("--from", args.t_from), ("--to", args.t_to)):
        if v is not None and not math.isfinite(v):
            raise CliError(f"{flag} must be a finite number of seconds")
    if args.t_from is not None and args.t_to is not None and args.t_to <= args.t_from:
        raise CliError(f"--to {args.t_to:g} must be after --from {args.t_from:g}")
    axes = tuple(dict.fromkeys(args.axis)) if args.axis else AXES
    try:
        result = analyse_session(path, axes=axes, loop=args.loop, t_from_s=args.t_from, t_to_s=args.t_to)
    except (AnalysisError, SessionFormatError) as exc:
        raise CliError(str(exc)) from None
    if args.plot:
        from app.core.analysis.plots import write_plots

        plot = Path(args.plot)
        if plot.suffix.lower() != ".png":
            raise CliError(f"--plot {plot}: give a .png file name")
        if not plot.parent.is_dir():
            raise CliError(f"--plot {plot}: folder {plot.parent} does not exist")
        write_plots(result, plot)
    doc = result.as_json()
    if args.json:
        print(json.dumps(doc, allow_nan=False))
        return 0
    _print(doc)
    return 0


def _f(v, fmt: str = ".3f") -> str:
    return "-" if v is None else format(v, fmt)


def _print(doc: dict) -> None:
    print(f"session:  {doc['session']} ({doc['protocol']})")
    print(f"span:     {doc['span_s'][0]:.2f}..{doc['span_s'][1]:.2f} s, {doc['samples']} samples at "
          f"{doc['fs_hz']:g} Hz")
    print(f"loop:     {doc['loop']} ({doc['reference']})")
    sp = doc["methods"]["spectra"]
    print(f"spectra:  Welch, {sp['window']} window {sp['nperseg']} samples, {int(sp['overlap'] * 100)} % overlap "
          f"({sp['resolution_hz']:.2f} Hz bins)")
    for w in doc["warnings"]:
        print(f"warning:  {w}")
    for name, a in doc["axes"].items():
        s = a["step_response"]
        b = a["buzz"]
        print(f"\n{name}")
        print(f"  step ({doc['loop']}, {s['windows_used']}/{s['windows_total']} windows): "
              f"rise {_f(s['rise_time_s'])} s  overshoot {_f(s['overshoot_pct'], '.1f')} %  "
              f"settling {_f(s['settling_time_s'])} s  peak time {_f(s['peak_time_s'])} s")
        for note in s["notes"]:
            print(f"    {note}")
        print(f"  buzz at rest ({_f(b['rest_s'], '.1f')} s): {_f(b['sign_flips_per_s'], '.1f')} duty sign flips/s, "
              f"duty rms {_f(b['duty_rms_permille'], '.1f')} permille, "
              f"joint p2p {_f(b['joint_p2p_counts'], '.1f')} counts")
        for q, by in a["spectra"].items():
            for reg in ("rest", "moving"):
                peaks = by[reg]["peaks"][:3]
                text = ", ".join(f"{p['freq_hz']:.1f} Hz {_f(p['level_db'], '.1f')} dB" for p in peaks) or "-"
                print(f"  {q:<12} {reg:<6} peaks: {text}")
    for p in doc["plots"]:
        print(f"plot:     {p}")
