"""``kardan identify friction``: Coulomb and viscous friction per axis and direction (issue 11).

::

    kardan identify friction [--axis yaw|roll|pitch ...] [--json] [--params FILE] [--link L]
                             [--toml OUT.toml]

Each axis is one ``friction`` test (``app/core/testkinds/friction.py``) run as a job, recorded
like any test (session, ``<session>.metrics.json``, a PNG per axis).  The torque model uses the
motor and gear constants of ``--params`` (default ``assets/gimbal.toml``) and the supply voltage
the device reports; nothing is read from a simulator.  The result is printed as a table (or one
JSON object with ``--json``) and as ``[friction.<axis>]`` tables a params file accepts
(``--toml`` writes them to a file).  Exit 0 done, 1 cancelled, 2 error (an aborted excitation
included: its reason is the message).
"""

from __future__ import annotations

import argparse
import json
import math
import sys

from app.cli import CliError
from app.cli.mav_args import add_signing_arg

AXIS_ORDER = ("yaw", "roll", "pitch")


def register(sub) -> None:
    p = sub.add_parser("identify", help="identify the gimbal: friction per axis and direction",
                       description="System identification experiments on a gimbal (issue 11).")
    isub = p.add_subparsers(dest="identify_command", metavar="WHAT")
    q = isub.add_parser("friction", help="Coulomb + viscous friction per direction, breakaway (stiction)",
                        description="Constant-rate JVEL passes both ways at five rates and slow duty ramps; "
                                    "at most 60 s of device time per axis.")
    q.add_argument("--axis", action="append", type=str.lower, choices=AXIS_ORDER, default=None,
                   help="axis to identify (repeatable; default all three)")
    q.add_argument("--params", default=None, metavar="FILE",
                   help="params file with the motor and gear constants (default assets/gimbal.toml)")
    q.add_argument("--json", action="store_true", help="print the result as one JSON object on stdout")
    q.add_argument("--toml", default=None, metavar="OUT", help="also write the [friction.*] tables to this file")
    q.add_argument("--link", default="sim", help="link string (default sim)")
    add_signing_arg(q)
    q.add_argument("--seed", type=int, default=0, help="simulator seed (sim link only; default 0)")
    q.add_argument("--sim-params", default=None, metavar="FILE",
                   help="sim link only: the simulated gimbal's own params file (what it is; never read by "
                        "the identification)")
    q.add_argument("--log-dir", default=None, help="folder of the session files (default: the data dir)")
    q.add_argument("--no-plot", action="store_true", help="do not write PNG plots")
    q.set_defaults(func=_cmd_friction)
    p.set_defaults(func=lambda args: (p.print_help(), 2)[1])


def run_job(args, specs, *, title, before=None, plots=True, **open_kw):
    """Open ``args.link``, run ``specs`` as a job on a lane (Ctrl-C cancels it) and return the
    :class:`app.core.testrun.RunOutcome`; CliError with the job's message when it failed."""
    from app.cli.mav_args import signing_kwargs
    from app.cli.test_cmd import _Bar, wait_job
    from app.core.jobs import JobLane
    from app.core.links import open_client, parse_link
    from app.core.testrun import start_test_run

    if parse_link(args.link).traits.replay:
        raise CliError("a recording cannot run an experiment; replay it with `kardan replay FILE --headless`")
    client = open_client(args.link, seed=args.seed, log_dir=args.log_dir, **signing_kwargs(args, link=args.link),
                         uart=True, **open_kw)
    bar = _Bar()
    try:
        if before is not None:
            before(client)
        job = start_test_run(JobLane(client), specs, link=args.link, recorder=client.recorder, title=title,
                             plots=plots, on_progress=lambda j: bar(j.fraction, j.label))
        wait_job(job, bar)
    finally:
        client.close()
    if job.state == "failed":
        raise CliError(job.error or f"{title or specs[0].name} failed")
    return job.result


def friction_specs(axes, params_path=None):
    """One ``friction`` TestSpec per axis, the motor model read from ``params_path``."""
    from app.core.testkinds import TestSpec
    from app.core.tuning.motor import axis_motor

    return [TestSpec("friction", axis=a, params={"motor": axis_motor(a, params_path).as_dict()}) for a in axes]


def _cmd_friction(args: argparse.Namespace) -> int:
    from app.core.links import parse_link
    from app.core.tuning.friction import FrictionFit, friction_toml

    link = parse_link(args.link)
    if link.traits.replay:
        raise CliError("a recording cannot run an identification; replay it with `kardan replay FILE --headless`")
    if args.sim_params is not None and not link.traits.simulator:
        raise CliError("--sim-params applies to the sim link only")
    axes = [a for a in AXIS_ORDER if a in (args.axis or AXIS_ORDER)]
    try:
        specs = friction_specs(axes, args.params)
    except ValueError as exc:
        raise CliError(f"--params: {exc}") from None
    kw = {}
    if args.sim_params is not None:
        kw["params_path"] = args.sim_params
    outcome = run_job(args, specs, title="identify friction", plots=not args.no_plot, **kw)
    done = [r for r in outcome.results if r.cancelled is None]
    fits = [FrictionFit.from_metrics(r.spec.axis, r.metrics) for r in done]
    toml = friction_toml(fits)
    if args.toml:
        with open(args.toml, "w", encoding="utf-8") as fh:
            fh.write(toml)
    where = sys.stderr if args.json else sys.stdout
    if args.json:
        doc = {"axes": {r.spec.axis: _axis_json(r) for r in done}, "toml": toml, "session": str(outcome.session),
               "metrics_file": str(outcome.metrics_file), "plots": outcome.plots}
        if outcome.cancelled:
            doc["cancelled"] = outcome.cancelled
        print(json.dumps(doc, allow_nan=False))
    else:
        for r in done:
            _print_axis(r)
        print()
        print(toml, end="")
    print(f"session: {outcome.session}", file=where)
    print(f"metrics: {outcome.metrics_file}", file=where)
    if outcome.cancelled:
        print(f"cancelled: {outcome.cancelled}", file=where)
        return 130 if outcome.cancelled.startswith("interrupted") else 1
    return 0


def _num(v):
    return None if isinstance(v, float) and not math.isfinite(v) else v


def _axis_json(r) -> dict:
    return {k: _num(v) for k, v in r.metrics.items()}


def _print_axis(r) -> None:
    from app.core.tuning.friction import FRICTION_KEYS, metric_unit

    m = r.metrics
    print(f"{r.spec.axis:<5}  supply {m['vbat_v']:.2f} V, {m['device_s']:.1f} s of device time, "
          f"fit residual {m['residual_rms_nm']:.4f} N m over {m['fit_bins']} bins")
    for k in FRICTION_KEYS:
        u = metric_unit(k)
        unit = "N m" if u == "nm" else "N m s/rad"
        print(f"       {k:<10} = {m[f'{k}_{u}']:8.4f} +/- {m[f'{k}_se_{u}']:.4f} {unit}")
    if r.spec.axis != "yaw":
        print(f"       gravity    = {m['gravity_sin_nm']:+.4f} sin(theta) {m['gravity_cos_nm']:+.4f} cos(theta) N m")
    print(f"       breakaway  = +{m['breakaway_pos_nm']:.4f} +/- {m['breakaway_pos_se_nm']:.4f} / "
          f"-{m['breakaway_neg_nm']:.4f} +/- {m['breakaway_neg_se_nm']:.4f} N m (duty ramps)")
