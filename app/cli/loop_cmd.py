"""``kardan loop``: measured frequency response and margins of a velocity or position loop.

::

    kardan loop --axis A --loop vel|pos [--json] [--plot PNG] [--link L] [--gains SET.toml]

One ``loop`` test (``app/core/testkinds/loop.py``) run as a job and recorded like any test.
Prints per direction the crossover frequency, gain and phase margins, Ms and |S| at the
stabilisation frequencies; ``--plot`` writes the Bode PNG (loop gain with margins marked, S
and T).  Exit 0 done, 1 cancelled, 2 error (an aborted excitation included).
"""

from __future__ import annotations

import json
import math
import sys

from app.cli.mav_args import add_signing_arg


def register(sub) -> None:
    q = sub.add_parser("loop", help="measure a loop's frequency response: crossover, margins, Ms",
                       description="Multisine on the loop reference, cross-spectra with coherence, "
                                   "python-control margins; per direction.")
    q.add_argument("--axis", required=True, type=str.lower, choices=("yaw", "roll", "pitch"))
    q.add_argument("--loop", required=True, type=str.lower, choices=("vel", "pos"))
    q.add_argument("--json", action="store_true", help="print the result as one JSON object on stdout")
    q.add_argument("--plot", default=None, metavar="PNG", help="write the Bode plot (both directions) here")
    q.add_argument("--gains", default=None, metavar="SET.toml", help="apply this gain-set file (RAM) first")
    q.add_argument("--link", default="sim", help="link string (default sim)")
    add_signing_arg(q)
    q.add_argument("--seed", type=int, default=0, help="simulator seed (sim link only; default 0)")
    q.add_argument("--log-dir", default=None, help="folder of the session files (default: the data dir)")
    q.set_defaults(func=_cmd_loop)


def _cmd_loop(args) -> int:
    from app.cli.identify_cmd import run_job
    from app.cli.test_cmd import _apply_gains, _gain_file
    from app.core.testkinds import TestSpec

    gains = _gain_file(args)
    spec = TestSpec("loop", axis=args.axis, loop=args.loop)

    def before(client):
        if gains is not None:
            _apply_gains(client, gains, args.gains)

    outcome = run_job(args, [spec], title=None, before=before, plots=False)
    result = outcome.results[0]
    if result.cancelled is None and args.plot:
        from app.core.experiments import plot_result

        plot_result(result, args.plot)
    where = sys.stderr if args.json else sys.stdout
    if args.json:
        doc = dict(outcome.doc)
        if args.plot:
            doc["plot"] = args.plot
        print(json.dumps(doc, allow_nan=False))
    elif result.cancelled is None:
        for d, m in result.metrics["directions"].items():
            s = ", ".join(f"{f} Hz {v:.2f}" for f, v in m["sensitivity_at_hz"].items() if v is not None)
            print(f"{args.loop} {args.axis} {d}: crossover {_f(m['crossover_hz'])} Hz, PM {_f(m['phase_margin_deg'])} "
                  f"deg, GM {_f(m['gain_margin_db'])} dB, Ms {_f(m['ms'])}; |S| {s}; "
                  f"{m['bins_used']} bins ({m['bins_rejected']} rejected, low coherence)")
    print(f"session: {outcome.session}", file=where)
    if args.plot:
        print(f"plot:    {args.plot}", file=where)
    if outcome.cancelled:
        return 130 if outcome.cancelled.startswith("interrupted") else 1
    return 0


def _f(v) -> str:
    return "n/a" if v is None or (isinstance(v, float) and not math.isfinite(v)) else f"{v:.3g}"
