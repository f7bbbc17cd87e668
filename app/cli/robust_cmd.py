"""``kardan robust``: a test file over varied plants and gain sets, on Dask distributed (issue 12).

::

    kardan robust assets/tests/seed.toml --vary payload_kg=0:0.5:6 --vary vbat_v=14:17:3 \\
        --gains assets/gains/seed-hardware.toml --gains assets/gains/factory.toml
    kardan robust FILE --vary payload_kg=0:0.5 --vary friction_coulomb_scale=0.5:2 --samples 64 --seed 1
    kardan robust FILE ... --scheduler tcp://10.0.0.5:8786

Without ``--samples`` the cases are the grid of every ``--vary``; with it a seeded Latin
hypercube.  Without ``--gains`` the firmware's factory gains.  Writes the table, the JSON
summary and the plots into ``--out`` (default ``robust-<test file stem>``) and prints the
summary (``--json``: the summary as one JSON object on stdout).  Exit status: 0 every case
of every set passed, 1 some case failed or raised, 2 bad input, 130 interrupted (what
finished is written).
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

from app.cli import CliError


def register(sub) -> None:
    from app.core.robust.variations import VARIABLES

    p = sub.add_parser("robust", help="run a test file over varied payloads, supplies, frictions ... (Dask)",
                       description="Robustness sweep: each case a fresh lock-step simulated gimbal. Quantities: "
                                   + ", ".join(VARIABLES))
    p.add_argument("file", help="test definition (.toml), e.g. assets/tests/seed.toml")
    p.add_argument("--gains", action="append", default=[], metavar="SET.toml",
                   help="gain-set file to compare (repeatable; default: the factory gains)")
    p.add_argument("--vary", action="append", default=[], metavar="NAME=LO:HI:N",
                   help="a quantity to vary, N values from LO to HI (repeatable)")
    p.add_argument("--samples", type=int, default=None, metavar="N",
                   help="N Latin hypercube cases over the --vary ranges instead of the grid")
    p.add_argument("--seed", type=int, default=0, help="sampling and sensor-noise seed (default 0)")
    p.add_argument("--params", default=None, metavar="BASE.toml", help="base plant parameters (default preset)")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--workers", type=int, default=None, metavar="N",
                   help="local Dask workers, one single-threaded process each (default: one per core; 0: no "
                        "Dask, a plain loop in this process)")
    g.add_argument("--scheduler", default=None, metavar="tcp://HOST:PORT", help="an existing Dask scheduler")
    p.add_argument("--out", default=None, metavar="DIR", help="output folder (default robust-<file stem>)")
    p.add_argument("--json", action="store_true", help="print the summary as one JSON object on stdout")
    p.set_defaults(func=_cmd_robust)


def _inputs(args):
    from app.core.gains import load_gain_set

    specs, varies, cases, base = _plant_cases(args, args.file)
    gain_sets = []
    for path in args.gains:
        try:
            gain_sets.append((Path(path).stem, load_gain_set(path)))
        except (ValueError, OSError) as exc:
            raise CliError(f"--gains {path}: {exc}") from None
    if len({n for n, _ in gain_sets}) != len(gain_sets):
        raise CliError("--gains: two sets with the same file name")
    return specs, varies, cases, base, gain_sets or [("factory", None)]


def _plant_cases(args, test_file):
    """The test file's specs, the ``--vary`` ranges, the cases (grid or ``--samples`` Latin
    hypercube), the base params; ``--workers`` checked."""
    from app.core.experiments import TestDefinitionError, load_test_file
    from app.core.robust.variations import grid_cases, lhs_cases, parse_vary
    from plant.params import load_params

    try:
        _meta, specs = load_test_file(test_file)
    except TestDefinitionError as exc:
        raise CliError(str(exc)) from None
    try:
        varies = [parse_vary(v) for v in args.vary]
    except ValueError as exc:
        raise CliError(str(exc)) from None
    if len({v.name for v in varies}) != len(varies):
        raise CliError("--vary: each quantity once")
    if args.samples is not None:
        if args.samples < 1:
            raise CliError("--samples must be >= 1")
        if not varies:
            raise CliError("--samples needs at least one --vary range")
        cases = lhs_cases(varies, args.samples, args.seed)
    else:
        for v in varies:
            if not v.n_given:
                raise CliError(f"--vary {v.name}={v.lo:g}:{v.hi:g}: a grid needs the number of levels, "
                               f"{v.name}={v.lo:g}:{v.hi:g}:N (or sample with --samples)")
        cases = grid_cases(varies)
    if args.workers is not None and args.workers < 0:
        raise CliError("--workers must be >= 0")
    try:
        base = load_params(args.params)
    except (ValueError, OSError) as exc:
        raise CliError(f"--params: {exc}") from None
    return specs, varies, cases, base


class _Progress:
    """``done/total, failures, ETA`` on stderr (a terminal redraws one line; else every 10 %)."""

    def __init__(self) -> None:
        self.t0 = time.monotonic()
        self.tty = sys.stderr.isatty()
        self._last_decile = -1

    def __call__(self, done: int, total: int, failures: int) -> None:
        el = time.monotonic() - self.t0
        eta = el / done * (total - done) if done else float("nan")
        line = f"{done}/{total} cases, {failures} failed to run, ETA {eta:.0f} s"
        if self.tty:
            filled = int(30 * done / max(1, total))
            sys.stderr.write(f"\r[{'#' * filled}{'.' * (30 - filled)}] {line}   ")
            if done == total:
                sys.stderr.write("\n")
            sys.stderr.flush()
        elif done * 10 // max(1, total) != self._last_decile:
            self._last_decile = done * 10 // max(1, total)
            print(line, file=sys.stderr, flush=True)


def _open_runner(args):
    from app.core.robust.engine import SweepRunner

    return SweepRunner(workers=args.workers, scheduler=args.scheduler)


def _cluster_error(args, exc: OSError) -> CliError:
    return CliError(f"--scheduler {args.scheduler}: {exc}" if args.scheduler else str(exc))


def _cmd_robust(args) -> int:
    from app.core.robust.engine import sweep_jobs
    from app.core.robust.report import write_all

    specs, varies, cases, base, gain_sets = _inputs(args)
    out = Path(args.out or f"robust-{Path(args.file).stem}")
    jobs = sweep_jobs(gain_sets, cases)
    try:
        with _open_runner(args) as runner:
            outcome = runner.run(specs, base, jobs, args.seed, progress=_Progress())
    except OSError as exc:
        raise _cluster_error(args, exc) from None
    varied = [v.name for v in varies]
    summary = write_all(outcome.rows, specs, varied, out, cancelled=outcome.cancelled, total=outcome.total)
    summary.update(workers=outcome.workers, batch=outcome.batch, wall_s=round(outcome.wall_s, 3),
                   sim_s=round(sum(r.get("sim_s", 0.0) for r in outcome.rows), 2))
    (out / "summary.json").write_text(json.dumps(summary, indent=2, allow_nan=False) + "\n", encoding="utf-8")
    if args.json:
        print(json.dumps(summary, allow_nan=False))
    else:
        _print_summary(summary)
    for f in summary["errors"]:
        print(f"error:   case {f['case']} ({f['gain_set']}, {f['params']}): {f['error']}", file=sys.stderr)
    print(f"output:  {out}", file=sys.stderr if args.json else sys.stdout)
    if outcome.cancelled:
        return 130
    ok = all(s["passed"] == s["cases"] for s in summary["gain_sets"].values()) and outcome.total == len(outcome.rows)
    return 0 if ok else 1


def _print_summary(s: dict) -> None:
    print(f"{s['cases']}/{s['total']} cases, {s['workers'] or 'no'} Dask workers, {s['wall_s']:.1f} s wall, "
          f"{s['sim_s']:.0f} s simulated")
    for name, g in s["gain_sets"].items():
        print(f"  {name:<24} pass {g['passed']}/{g['cases']} ({100 * (g['pass_rate'] or 0):.0f} %)"
              + (f", {g['errors']} raised" if g["errors"] else ""))
    w = s.get("worst_case")
    if w:
        print(f"worst:   {w['metric']} = {w['value']} ({w['gain_set']}, limit {w['limit']}) at {w['params']}")
    for metric, per in s["worst"].items():
        cells = "  ".join(f"{n}={_num(v['value'])}{'' if v['passed'] else '!'}" for n, v in per.items())
        print(f"  {metric:<58} {cells}")


def _num(v) -> str:
    return "nan" if v is None else f"{v:.4g}"


# -- kardan tune --robust (the flags hooked into app/cli/tune_cmd.py) ---------------------------
def add_tune_robust_arguments(p) -> None:
    """``kardan tune``'s robust-tuning flags (app.core.tuning.robust_tune)."""
    g = p.add_argument_group("robust tuning (--robust: the gains with the best worst case over varied plants)")
    g.add_argument("--robust", action="store_true",
                   help="tune the nominal plant, then scale its loop gains per axis to the best worst case over "
                        "the --vary cases (simulated, lock-step)")
    g.add_argument("--vary", action="append", default=[], metavar="NAME=LO:HI:N",
                   help="with --robust: a quantity to vary (repeatable; names as in kardan robust)")
    g.add_argument("--samples", type=int, default=None, metavar="N",
                   help="with --robust: N Latin hypercube cases instead of the grid (seeded by --seed)")
    w = g.add_mutually_exclusive_group()
    w.add_argument("--workers", type=int, default=None, metavar="N",
                   help="with --robust: local Dask workers (default one per core; 0: no Dask)")
    w.add_argument("--scheduler", default=None, metavar="tcp://HOST:PORT", help="with --robust: a Dask scheduler")
    g.add_argument("--tests", default=None, metavar="FILE",
                   help="with --robust: the test file of every case (default assets/tests/seed.toml)")
    g.add_argument("--out", default=None, metavar="SET.toml", help="with --robust: write the proposed gain set")


def cmd_tune_robust(args) -> int:
    """``kardan tune --robust``: exit 0 when the proposed set settles every position step
    without a limit cycle in every case, 1 when not, 2 bad input, 130 interrupted."""
    from app.core.tuning.autotune import SEED_TESTS
    from app.core.tuning.robust_tune import robust_tune

    if not args.vary:
        raise CliError("--robust needs at least one --vary NAME=LO:HI:N")
    if args.apply or args.save:
        raise CliError("--robust proposes a set for the varied plants: write it with --out and apply it with "
                       "kardan gains apply (not --apply/--save)")
    if args.link not in ("sim", "direct"):
        raise CliError("--robust evaluates simulated plants: --link must be sim or direct")
    specs, varies, cases, base = _plant_cases(args, args.tests or SEED_TESTS)
    axes = tuple(dict.fromkeys(args.axis or ("yaw", "roll", "pitch")))
    try:
        with _open_runner(args) as runner:
            out = robust_tune(cases, specs=specs, base_params=base, seed=args.seed, axes=axes,
                              objective=args.objective, params_path=args.params, runner=runner,
                              progress=lambda text: print(text, file=sys.stderr, flush=True))
    except OSError as exc:
        raise _cluster_error(args, exc) from None
    except (RuntimeError, ValueError) as exc:
        raise CliError(str(exc)) from None
    if args.out:
        from app.core.gains import save_gain_set

        try:
            save_gain_set(args.out, out.proposed, {"name": Path(args.out).stem,
                                                   "source": f"kardan tune --robust over {len(cases)} cases"})
        except OSError as exc:
            raise CliError(f"--out {args.out}: {exc.strerror or exc}") from None
    doc = out.as_json()
    if args.json:
        print(json.dumps(doc, allow_nan=False))
    else:
        _print_tune(doc, out)
    return 0 if out.scores["proposed"].violations == 0 else 1


def _print_tune(doc: dict, out) -> None:
    print(f"robust tune over {doc['cases']} cases (varied: {', '.join(doc['varied'])}), axes {' '.join(doc['axes'])}: "
          f"{doc['candidates']} candidate sets, {doc['workers'] or 'no'} Dask workers, {doc['wall_s']:.1f} s")
    print(f"  {'set':<9} {'violations':>10} {'cost':>8} {'pass':>6}  worst case per metric")
    for name in ("present", "nominal", "proposed"):
        w = doc[name]["worst"]
        rate = "-" if w["pass_rate"] is None else f"{100 * w['pass_rate']:.0f} %"
        cells = "  ".join(f"{m.rsplit('.', 1)[0]}={_num(v['value'])}" for m, v in w["worst"].items()
                          if m.endswith("residual_peak_deg"))
        print(f"  {name:<9} {w['violations']:>10} {_num(w['cost']):>8} {rate:>6}  {cells}")
    start = doc["proposed"]["start"]
    scales = "  ".join(f"{a}: {start.get(a, 'nominal')} vel x{s['vel']:g} pos x{s['pos']:g}"
                       for a, s in doc["proposed"]["scales"].items())
    print(f"proposed = scaled {scales}" + ("" if out.improved else " (no candidate beat the nominal set)"))
    if out.present_better:
        print("the present set's worst case is better than every candidate's: keep it")
    for key in sorted(out.proposed):
        a, b = out.nominal[key], out.proposed[key]
        if a != b:
            print(f"  {key!s:<14} nominal K={a.K:<9.4g} Ti={a.Ti_s:<7.4g}  proposed K={b.K:<9.4g} Ti={b.Ti_s:<7.4g}")


def robust_flags_alone(args) -> None:
    """Refuse the robust-only flags of ``kardan tune`` without ``--robust``."""
    given = [f for f, v in (("--vary", args.vary), ("--samples", args.samples), ("--workers", args.workers),
                            ("--scheduler", args.scheduler), ("--tests", args.tests), ("--out", args.out))
             if v not in (None, [])]
    if given:
        raise CliError(f"{', '.join(given)}: only with --robust")
