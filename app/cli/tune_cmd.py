"""``kardan tune``: identify the velocity plant, design the cascade, verify it (issue 11 part 3).

::

    kardan tune [--axis yaw|roll|pitch ...] [--json] [--apply] [--save]
                [--objective stabilise|track] [--link L] [--params FILE] [--gains SET.toml]

Nothing is written to the device without ``--apply`` (RAM) or ``--save`` (RAM and flash),
and then only when the verification passed; ``--gains`` first writes a gain-set file to RAM
(read back and confirmed), which is then the present set the tune starts from, compares
with and leaves in RAM.  Exit status: 0 verified, 1 the verification
failed, 2 an error (including an aborted or cancelled experiment).
"""

from __future__ import annotations

import json
import sys

from app.cli import CliError
from app.cli.mav_args import add_signing_arg, signing_kwargs


def register(sub) -> None:
    p = sub.add_parser("tune", help="identify the gimbal, propose gains and verify them on the seed tests",
                       description="Auto-tune: duty-step identification, loop-shaping design, A/B verification.")
    p.add_argument("--axis", action="append", type=str.lower, choices=("yaw", "roll", "pitch"), default=None,
                   help="axis to tune (repeatable; default all three)")
    p.add_argument("--json", action="store_true", help="print the outcome as one JSON object on stdout")
    p.add_argument("--apply", action="store_true", help="write the proposed set to RAM after it verified")
    p.add_argument("--save", action="store_true", help="also store it in flash (implies --apply)")
    p.add_argument("--objective", default="stabilise", choices=("stabilise", "track"),
                   help="stabilise: most integral action; track: most velocity-loop gain")
    p.add_argument("--link", default="sim", help="link string (default: sim)")
    add_signing_arg(p)
    p.add_argument("--seed", type=int, default=0, help="simulator seed (sim link only)")
    p.add_argument("--params", default=None, help="params file with the motor and gear constants "
                                                  "(default assets/gimbal.toml)")
    p.add_argument("--log-dir", default=None, help="folder of the verification session files")
    p.add_argument("--gains", default=None, metavar="SET.toml",
                   help="write this gain-set file to RAM first (confirmed): the present set of the A/B, "
                        "e.g. assets/gains/seed-hardware.toml for the seed's Table 3.1")
    from app.cli.robust_cmd import add_tune_robust_arguments

    add_tune_robust_arguments(p)  # --robust --vary ... (issue 12, app/core/tuning/robust_tune.py)
    p.set_defaults(func=_cmd_tune)


def run_tune_job(client, **kw):
    """``run_tune`` as a job on a lane of ``client``, waited for as the CLI does (Ctrl-C
    cancels it: the job ends, the present gains are written back, exit 2 with the reason)."""
    from app.cli.test_cmd import _Bar, wait_job
    from app.core.jobs import JobLane
    from app.core.tuning.autotune import run_tune

    bar = _Bar()
    job = JobLane(client).start("tune", lambda c, j: run_tune(c, progress=j.progress, token=j.token, **kw),
                                on_progress=lambda j: bar(j.fraction, j.label))
    wait_job(job, bar)
    if job.state == "cancelled":
        raise CliError(f"tune cancelled: {job.reason}")
    if job.state == "failed":
        raise CliError(job.error or "tune failed")
    return job.result


def _apply_start_set(client, gains, path: str) -> None:
    """Write ``gains`` to RAM and confirm them by reading back (``--gains``)."""
    from app.core.gains import apply_and_confirm
    from protocol.errors import CommandRejected

    try:
        apply_and_confirm(client, gains)
    except (ValueError, CommandRejected) as exc:
        raise CliError(f"--gains {path}: {exc}") from None


def _cmd_tune(args) -> int:
    from app.cli.robust_cmd import cmd_tune_robust, robust_flags_alone

    if args.robust:
        return cmd_tune_robust(args)
    robust_flags_alone(args)
    from app.core.links import open_client
    from app.core.tuning.autotune import residual_summary
    from plant.params import load_params

    axes = tuple(dict.fromkeys(args.axis or ("yaw", "roll", "pitch")))
    try:
        load_params(args.params)
    except ValueError as exc:
        raise CliError(f"--params: {exc}") from None
    start_set = None
    if args.gains:
        from app.core.gains import load_gain_set

        try:
            start_set = load_gain_set(args.gains)
        except ValueError as exc:
            raise CliError(f"--gains: {exc}") from None
    client = open_client(args.link, seed=args.seed, record=False, uart=True, **signing_kwargs(args, link=args.link))
    try:
        if start_set is not None:
            _apply_start_set(client, start_set, args.gains)
        out = run_tune_job(client, axes=axes, objective=args.objective, params=args.params,
                           apply=args.apply or args.save, save=args.save, link=args.link, log_dir=args.log_dir)
    finally:
        client.close()
    if args.json:
        print(json.dumps(out.as_json(), allow_nan=False))
        return 0 if out.passed else 1
    for name, m in out.models.items():
        print(f"plant {name}: K={m['K_rad_s']:.3g} rad/s per duty, d0={m['d0']:.3g}, tau={m['tau_s'] * 1000:.1f} ms, "
              f"delay={m['delay_ticks']}")
    for key in sorted(out.proposed):
        a, b = out.present.get(key), out.proposed[key]
        mark = "" if a == b else "   *"
        print(f"{key!s:<14} present K={a.K:<9.4g} Ti={a.Ti_s:<7.4g}  proposed K={b.K:<9.4g} Ti={b.Ti_s:<7.4g}{mark}")
    for key, m in out.margins.items():
        src = "measured" if key.startswith("VEL") else "model"
        print(f"margins {key:<14} ({src}) fc={m['crossover_hz']} Hz PM={m['pm_deg']} deg GM={m['gm_db']} dB "
              f"Ms={m['ms']}")
    for line in out.unmet:
        print(f"UNMET {line}")
    for row in out.verify["tests"]:
        if row["failures"]:
            print(f"FAIL  {row['name']}: {'; '.join(row['failures'])}")
    if out.kept_present:
        print(f"kept the present gains of {', '.join(out.kept_present)} (their tuned gains lost the A/B)")
    for line in residual_summary(out):
        print(line)
    print(f"{'VERIFIED' if out.passed else 'NOT VERIFIED'}: device time {out.device_s:.0f} s; "
          f"{'applied to RAM' if out.applied else 'nothing written'}{', saved' if out.saved else ''}")
    for s in out.sessions:
        print(f"session: {s}", file=sys.stdout)
    return 0 if out.passed else 1
