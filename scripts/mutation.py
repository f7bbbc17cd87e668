#!/usr/bin/env python3
"""Mutation testing of Kardan's core modules with mutmut (slow: run by hand, not in CI).

    .venv/bin/python scripts/mutation.py                    # every target, one mutmut session
    .venv/bin/python scripts/mutation.py gains controller   # some targets
    .venv/bin/python scripts/mutation.py --list             # targets, their modules and tests
    .venv/bin/python scripts/mutation.py firmware --retest  # after adding tests: re-run the survivors

The targets are mutated in a scratch copy of the work tree (the files git tracks plus
untracked ones it does not ignore, as they were on disk at the start), whose pyproject.toml
gets a ``[tool.mutmut]`` section that mutates only the targets' modules and selects only the
tests listed for them; mutmut then runs, for each mutant, only the selected tests that reach
the mutated function.  ``--sample N`` runs a seeded random sample of N mutants per target.
Everything runs under ``nice -n 19`` with one mutant at a time by default (``--jobs``), so
a shared machine stays usable.

Results go to ``--out`` (default ``build/mutation``): ``summary.md`` with the kill rate per
module (killed + timeout over all mutants; "no tests" counts as not killed) and
``<target>-survivors.txt`` with the diff of every mutant that survived.  ``--retest`` copies
the current ``tests/`` into the scratch copy of the last run and lets mutmut re-run, against
the changed test files, the survivors of the functions those files reach (mutmut's
incremental mode); the other verdicts are kept.
"""

from __future__ import annotations

import argparse
import fnmatch
import json
import math
import os
import random
import re
import shutil
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent

#: target -> (modules to mutate (globs), tests to run).  Tests are the ones that exercise the
#: modules directly; slow real-time end-to-end tests are left out (a mutant would cost minutes).
TARGETS: dict[str, tuple[list[str], list[str]]] = {
    "protocol-uart": (["protocol/uart/*.py"],
                      ["tests/protocol/test_uart_*.py", "tests/plant/test_fw_commands.py",
                       "tests/app/core/test_recording.py"]),  # the recorder's tests drive the batch decoder
    "protocol-mavlink": (["protocol/mavlink/*.py"],
                         ["tests/protocol/test_mav_*.py", "tests/plant/test_mav_server.py"]),
    "protocol-core": (["protocol/types.py", "protocol/errors.py", "protocol/links.py", "protocol/client.py"],
                      ["tests/protocol", "tests/app/core/test_session.py"]),
    "firmware": (["plant/firmware.py", "plant/firmware_*.py", "plant/fw_*.py", "plant/firmware/*.py"],
                 ["tests/plant/test_fw_*.py", "tests/plant/test_controller.py",
                  "tests/integration/test_uart_closed_loop.py", "tests/integration/test_uart_factory_gains.py"]),
    "estimator": (["plant/estimator.py"],
                  ["tests/plant/test_fw_blocks.py", "tests/plant/test_estimator*_mutants.py",
                   "tests/plant/test_fw_mutants.py", "tests/plant/test_fastfw_mutants.py",  # (+pi wraps)
                   "tests/integration/test_uart_closed_loop.py"]),
    "controller": (["plant/controller.py"],
                   ["tests/plant/test_controller.py", "tests/plant/test_fw_blocks.py",
                    "tests/plant/test_fw_commands.py"]),
    "metrics": (["app/core/metrics.py"],
                ["tests/app/core/test_metrics.py", "tests/app/core/test_metrics*_mutants.py",
                 "tests/app/core/test_experiments.py"]),
    "gains": (["app/core/gains.py"],
              ["tests/app/core/test_gains_*.py", "tests/app/core/test_session.py",
               "tests/app/qt/test_qt_gains.py"]),
    # the compiled firmware tick (numba): run as plain Python, see NO_JIT
    "fastfw": (["plant/fastfw.py", "plant/fastfw_kernel.py"], ["tests/plant/test_fastfw*.py"]),
    "recorder": (["app/core/recording.py", "app/core/kdlog.py", "app/core/session_telemetry.py"],
                 ["tests/app/core/test_recording.py", "tests/app/core/test_recording_mutants.py",
                  "tests/app/core/test_kdlog*_mutants.py", "tests/app/core/test_session_telemetry*_mutants.py",
                  "tests/app/core/test_replay.py", "tests/app/core/test_export.py"]),
}

#: targets whose modules are numba kernels.  mutmut leaves decorated functions alone, so in
#: their scratch copy the ``@njit(...)`` lines of the mutated modules are removed, and their
#: tests run with ``NUMBA_DISABLE_JIT=1``: every kernel is then the plain Python function numba
#: would compile (what ``@njit`` gives under that flag anyway), and a mutant costs no compile.
#: They run in a mutmut session of their own (``run-nojit``: the flag would make every other
#: target's simulator pure Python too).
NO_JIT = {"fastfw"}
NJIT_RE = re.compile(r"^@njit(\(.*\))?[ \t]*\n", re.MULTILINE)

#: pytest options of every mutant run: file order (a mutant's verdict must not depend on a
#: shuffle), stop at the first failure (a killed mutant needs no more tests), no pytest-timeout
#: (mutmut times each mutant itself; the first run in a fresh copy JIT-compiles the plant's
#: numba kernels, minutes on a loaded machine)
PYTEST_ARGS = ["-p", "no:randomly", "-p", "no:cacheprovider", "--timeout=0", "-x", "-q",
               # 20 s of a real-time UDP gimbal (the server's stream scheduling, not the protocol)
               "--deselect=tests/protocol/test_mav_hardening.py::test_torn_frame_of_one_peer_does_not_hold_back_another"]
#: what tests read besides the code (parameter presets, test files, gain sets, docs)
ALSO_COPY = ["assets", "docs", "README.md", "bench", "scripts"]
NAME_RE = re.compile(r"^(?P<module>.+?)\.x[_ǁ]")


def tree_files(root: Path) -> list[str]:
    out = subprocess.run(["git", "ls-files", "-co", "--exclude-standard", "-z"], cwd=root, check=True,
                         capture_output=True).stdout.decode()
    return [f for f in out.split("\0") if f and (root / f).is_file()]


def modules_of(patterns: list[str], files: list[str]) -> list[str]:
    return sorted(f for f in files if f.endswith(".py") and any(fnmatch.fnmatch(f, p) for p in patterns))


def tests_of(patterns: list[str], files: list[str]) -> list[str]:
    """Test files (globs expanded against the tree) and folders, as pytest arguments."""
    out = []
    for p in patterns:
        if any(ch in p for ch in "*?["):
            out += sorted(f for f in files if fnmatch.fnmatch(f, p))
        elif (ROOT / p).exists():
            out.append(p)
    return out


def toml_list(items: list[str]) -> str:
    return "[" + ", ".join(json.dumps(i) for i in items) + "]"


def snapshot(dst: Path, files: list[str]) -> None:
    """Copy the tree once, so that edits made while a long run goes on do not mix in."""
    if dst.exists():
        shutil.rmtree(dst)
    for f in files:
        (dst / f).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(ROOT / f, dst / f)


def group(name: str) -> str:
    """The mutmut session a target runs in: ``"nojit"`` (``NO_JIT``) or ``""``."""
    return "nojit" if name in NO_JIT else ""


def groups(names: list[str]) -> list[tuple[str, list[str]]]:
    """``names`` split by session, in order: ``[("", [...]), ("nojit", [...])]`` (empty ones left out)."""
    out: dict[str, list[str]] = {}
    for n in names:
        out.setdefault(group(n), []).append(n)
    return sorted(out.items())


def run_dir(work_root: Path, tag: str) -> Path:
    return work_root / ("run-" + tag if tag else "run")


def out_file(out: Path, stem: str, tag: str, ext: str) -> Path:
    """``out/stem.ext`` of the plain session, ``out/stem-TAG.ext`` of another."""
    return out / f"{stem}{'-' + tag if tag else ''}.{ext}"


def session_env(tag: str) -> dict[str, str]:
    return {"NUMBA_DISABLE_JIT": "1"} if tag == "nojit" else {}


def strip_njit(path: Path) -> None:
    """Remove the ``@njit(...)`` lines of a module (a ``NO_JIT`` target's, in the scratch copy)."""
    path.write_text(NJIT_RE.sub("", path.read_text()))


def prepare(work: Path, tree: Path, modules: list[str], tests: list[str], tag: str = "") -> None:
    """A scratch copy of the snapshot with a [tool.mutmut] section for one session."""
    if work.exists():
        shutil.rmtree(work)
    shutil.copytree(tree, work)
    if tag == "nojit":
        for m in modules:
            strip_njit(work / m)
    with (work / "pyproject.toml").open("a") as fh:
        fh.write("\n[tool.mutmut]\n"
                 f"source_paths = {toml_list(['app', 'plant', 'protocol'])}\n"
                 f"only_mutate = {toml_list(modules)}\n"
                 f"also_copy = {toml_list(ALSO_COPY)}\n"
                 f"pytest_add_cli_args_test_selection = {toml_list(tests)}\n"
                 f"pytest_add_cli_args = {toml_list(PYTEST_ARGS)}\n")


def mutmut(work: Path, *args: str, log: Path | None = None) -> str:
    """Run mutmut in ``work``; its output goes to ``log`` if given (a long run), else is returned.

    A ``run-nojit`` session (``NO_JIT``) runs with ``NUMBA_DISABLE_JIT=1``."""
    cmd = ["nice", "-n", "19", sys.executable, "-m", "mutmut", *args]
    env = dict(os.environ, QT_QPA_PLATFORM="offscreen", PYTHONDONTWRITEBYTECODE="1",
               **session_env("nojit" if work.name == "run-nojit" else ""))
    if log is not None:
        with log.open("w") as fh:
            proc = subprocess.run(cmd, cwd=work, env=env, stdout=fh, stderr=subprocess.STDOUT, text=True)
        if proc.returncode != 0:
            raise RuntimeError(f"mutmut {' '.join(args)} failed in {work} (exit {proc.returncode}); see {log}")
        return ""
    proc = subprocess.run(cmd, cwd=work, env=env, capture_output=True, text=True)
    if proc.returncode != 0:
        tail = (proc.stderr or proc.stdout or "")[-2000:]
        raise RuntimeError(f"mutmut {' '.join(args)} failed in {work} (exit {proc.returncode}): {tail}")
    return proc.stdout


def statuses(results: str) -> dict[str, str]:
    """``mutmut results --all true`` -> {mutant name: status}."""
    out = {}
    for line in results.splitlines():
        name, sep, status = line.strip().rpartition(": ")
        if sep and NAME_RE.match(name):
            out[name] = status
    return out


def tally(results: str) -> dict[str, dict[str, int]]:
    """``mutmut results --all true`` -> {module: {status: count}} (mutants not run left out)."""
    per: dict[str, dict[str, int]] = {}
    for name, status in statuses(results).items():
        m = NAME_RE.match(name)
        if status != "not checked":
            counts = per.setdefault(m.group("module"), {})
            counts[status] = counts.get(status, 0) + 1
    return per


def kill_rate(counts: dict[str, int]) -> tuple[int, int]:
    total = sum(v for k, v in counts.items() if k not in ("skipped", "not checked"))
    return counts.get("killed", 0) + counts.get("timeout", 0), total


def wilson(k: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """95 % interval of a kill rate measured on a random sample of ``n`` mutants."""
    if n == 0:
        return 0.0, 1.0
    p = k / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return max(0.0, centre - half), min(1.0, centre + half)


def module_file(module: str, files: list[str]) -> str:
    """``plant.firmware`` -> ``plant/firmware.py`` (or the package's ``__init__.py``)."""
    path = module.replace(".", "/")
    return path + ".py" if path + ".py" in files else path + "/__init__.py"


def run_targets(names: list[str], work_root: Path, out: Path, jobs: int, files: list[str], sample: int = 0,
                seed: int = 0) -> list[dict]:
    """Mutate the targets of one session (``group``) together in one copy of the snapshot
    ``work_root/tree`` (``run_dir``).

    One mutmut session for all of them: the mutants are generated, the tests mapped to the
    functions they reach and the clean run made once; each mutant then runs only the selected
    tests that reach its function.  ``sample`` > 0 runs a seeded random sample of that many
    mutants per target (all of them if it has fewer); its kill rate is then an estimate,
    reported with its 95 % interval.
    """
    modules = {n: modules_of(TARGETS[n][0], files) for n in names}
    for n, mods in modules.items():
        if not mods:
            raise SystemExit(f"mutation: target {n}: no module matches {TARGETS[n][0]}")
    tests = list(dict.fromkeys(t for n in names for t in tests_of(TARGETS[n][1], files)))
    owner = {m: n for n, mods in modules.items() for m in mods}
    tag = group(names[0])
    work = run_dir(work_root, tag)
    prepare(work, work_root / "tree", sorted(owner), tests, tag)
    t0 = time.monotonic()
    print(f"== {' '.join(names)}: {len(owner)} modules <- {' '.join(tests)}"
          f"{' (NUMBA_DISABLE_JIT=1)' if tag == 'nojit' else ''}", flush=True)
    run_log = out_file(out, "run", tag, "log")
    chosen: dict[str, list[str]] = {}
    population: dict[str, int] = {}

    def target_of(mutant: str) -> str | None:
        m = NAME_RE.match(mutant)
        return owner.get(module_file(m.group("module"), files)) if m else None

    if sample > 0:
        # generate the mutants and the test map only (a filter that matches nothing), then pick
        try:
            mutmut(work, "run", "--max-children", str(jobs), "kardan-generate-only",
                   log=out_file(out, "generate", tag, "log"))
        except RuntimeError:
            pass  # mutmut stops at "nothing matches" once the mutants and stats are stored
        chosen, population = pick(names, work, target_of, sample, seed)
        picked = [m for n in names for m in chosen[n]]
        if not picked:
            raise RuntimeError(f"mutmut generated no mutants; see {out_file(out, 'generate', tag, 'log')}")
        out_file(out, "sample", tag, "json").write_text(json.dumps({"chosen": chosen, "population": population}))
        mutmut(work, "run", "--max-children", str(jobs), *picked, log=run_log)
    else:
        mutmut(work, "run", "--max-children", str(jobs), log=run_log)
    runs = collect(names, work, out, files, chosen, population)
    print(f"   {time.monotonic() - t0:.0f} s", flush=True)
    return runs


def pick(names: list[str], work: Path, target_of, sample: int, seed: int) -> tuple[dict, dict]:
    """The seeded sample of ``sample`` mutants per target, and each target's mutant count."""
    every = sorted(statuses(mutmut(work, "results", "--all", "true")))
    rng = random.Random(seed)
    chosen, population = {}, {}
    for n in names:
        mine = [m for m in every if target_of(m) == n]
        population[n] = len(mine)
        chosen[n] = sorted(rng.sample(mine, min(sample, len(mine))))
    return chosen, population


def _function_sources(path: Path) -> dict[str, str]:
    """Every function of a mutated file (mutmut's ``mutants/`` copy) by name, as source text."""
    import ast

    text = path.read_text()
    lines = text.splitlines()
    return {node.name: "\n".join(lines[node.lineno - 1 : node.end_lineno])
            for node in ast.walk(ast.parse(text)) if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef)}


def mutant_diff(work: Path, mutant: str, files: list[str], cache: dict) -> str:
    """The diff of one mutant against the original function, read from the mutated copy
    (as ``mutmut show`` prints it, without a process per mutant); ``mutmut show`` if that fails."""
    import difflib

    m = NAME_RE.match(mutant)
    try:
        path = module_file(m.group("module"), files)
        if path not in cache:
            cache[path] = _function_sources(work / "mutants" / path)
        funcs = cache[path]
        func = mutant.rsplit(".", 1)[1]
        plain = func.rsplit("__mutmut_", 1)[0]
        # each copy is named after its mutant: compare them under the function's own name
        orig = funcs[plain + "__mutmut_orig"].replace(plain + "__mutmut_orig", plain, 1).splitlines()
        new = funcs[func].replace(func, plain, 1).splitlines()
        return "\n".join(difflib.unified_diff(orig, new, path, path, lineterm="", n=3)) + "\n"
    except Exception:  # noqa: BLE001 - an odd name or layout: let mutmut print it
        return mutmut(work, "show", mutant)


def collect(names: list[str], work: Path, out: Path, files: list[str], chosen: dict, population: dict) -> list[dict]:
    """Kill rates and survivors' diffs per target from the mutmut state in ``work`` (mutants
    not run yet, e.g. of a run stopped early, are left out of the counts)."""
    owner = {m: n for n in names for m in modules_of(TARGETS[n][0], files)}

    def target_of(mutant: str) -> str | None:
        m = NAME_RE.match(mutant)
        return owner.get(module_file(m.group("module"), files)) if m else None

    final = statuses(mutmut(work, "results", "--all", "true"))
    runs = []
    for n in names:
        mine = {m: st for m, st in final.items() if target_of(m) == n}
        per = tally("\n".join(f"{m}: {st}" for m, st in mine.items()))
        survivors = sorted(m for m, st in mine.items() if st in ("survived", "no tests", "suspicious"))
        cache: dict = {}
        with (out / f"{n}-survivors.txt").open("w") as fh:
            for m in survivors:
                fh.write(f"# {m}: {mine[m]}\n" + mutant_diff(work, m, files, cache) + "\n")
        for module, counts in sorted(per.items()):
            killed, total = kill_rate(counts)
            print(f"   {module}: {killed}/{total} killed ({100 * killed / max(total, 1):.1f} %) {counts}", flush=True)
        print(f"   {n}: {len(survivors)} not killed; diffs in {out / (n + '-survivors.txt')}", flush=True)
        runs.append({"target": n, "modules": per, "tests": tests_of(TARGETS[n][1], files),
                     "sampled": len(chosen.get(n, [])), "population": population.get(n, 0)})
    return runs


def write_summary(out: Path, runs: list[dict]) -> None:
    lines = ["| target | module | killed | mutants run | kill rate | survived | no tests | timeout |",
             "|---|---|---|---|---|---|---|---|"]
    for r in runs:
        for module, counts in sorted(r["modules"].items()):
            killed, total = kill_rate(counts)
            rate = f"{100 * killed / max(total, 1):.1f} %"
            if r.get("sampled"):
                lo, hi = wilson(killed, total)
                rate += f" ({100 * lo:.0f}-{100 * hi:.0f} %)"
            lines.append(f"| {r['target']} | `{module}` | {killed} | {total} | {rate} | "
                         f"{counts.get('survived', 0)} | {counts.get('no tests', 0)} | {counts.get('timeout', 0)} |")
        if r.get("sampled"):
            lines.append(f"| {r['target']} | (sample) | | {r['sampled']} of {r['population']} | | | | |")
    (out / "summary.md").write_text("\n".join(lines) + "\n")
    (out / "summary.json").write_text(json.dumps(runs, indent=2) + "\n")


def retest(names: list[str], work: Path, out: Path, jobs: int, files: list[str]) -> list[dict]:
    """Refresh ``tests/`` in the scratch copy ``work`` and re-run the survivors mutmut resets.

    The rest of the tree the new tests may lean on (fakes, harnesses, modules that are not
    mutated: e.g. a testability hook added since) is refreshed too; the mutated modules and
    ``pyproject.toml`` are kept as the run made them, so a retest is meaningful only while
    those are unchanged.
    """
    mutated = {m for n in names for m in modules_of(TARGETS[n][0], files)}
    for f in files:
        if f not in mutated and f != "pyproject.toml" and (ROOT / f).is_file():
            for dst in (work / f, work / "mutants" / f):
                dst.parent.mkdir(parents=True, exist_ok=True)
                if not dst.exists() or dst.read_bytes() != (ROOT / f).read_bytes():
                    shutil.copy2(ROOT / f, dst)
    tag = group(names[0])
    chosen, population = saved_sample(out, tag)
    picked = [m for n in names for m in chosen.get(n, [])]
    mutmut(work, "run", "--max-children", str(jobs), *picked, log=out_file(out, "retest", tag, "log"))
    return collect(names, work, out, files, chosen, population)


def saved_sample(out: Path, tag: str) -> tuple[dict, dict]:
    """The sample a session's last run picked (``sample[-TAG].json``), or none."""
    path = out_file(out, "sample", tag, "json")
    if not path.exists():
        return {}, {}
    saved = json.loads(path.read_text())
    return saved["chosen"], saved["population"]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("targets", nargs="*", help=f"targets (default: all): {', '.join(TARGETS)}")
    ap.add_argument("--list", action="store_true", help="show the targets and exit")
    ap.add_argument("--jobs", type=int, default=1, help="mutants run at once (default 1)")
    ap.add_argument("--sample", type=int, default=0, metavar="N",
                    help="run a seeded random sample of N mutants per target (default: all)")
    ap.add_argument("--seed", type=int, default=0, help="seed of --sample (default 0)")
    ap.add_argument("--report-only", action="store_true",
                    help="summarise the mutants already run in --work (a run stopped early) and exit")
    ap.add_argument("--retest", action="store_true",
                    help="copy the current tests into --work's last run and re-run the survivors they reach")
    ap.add_argument("--out", type=Path, default=ROOT / "build" / "mutation", help="result folder")
    ap.add_argument("--work", type=Path, default=Path(os.environ.get("TMPDIR", "/tmp")) / "kardan-mutation",
                    help="scratch folder for the mutated copies")
    args = ap.parse_args(argv)
    unknown = [t for t in args.targets if t not in TARGETS]
    if unknown:
        print(f"mutation: unknown target(s) {', '.join(unknown)}; known: {', '.join(TARGETS)}", file=sys.stderr)
        return 2
    files = tree_files(ROOT)
    if args.list:
        for name, (patterns, tests) in TARGETS.items():
            print(f"{name}: {' '.join(modules_of(patterns, files))} <- {' '.join(tests_of(tests, files))}")
        return 0
    try:
        import mutmut  # noqa: F401
    except ImportError:
        print("mutation: mutmut is not installed: pip install -e '.[mutation]'", file=sys.stderr)
        return 2
    args.out.mkdir(parents=True, exist_ok=True)
    names = args.targets or list(TARGETS)
    runs = []
    if not (args.report_only or args.retest):
        snapshot(args.work / "tree", files)
    for tag, mine in groups(names):
        work = run_dir(args.work, tag)
        if args.report_only:
            chosen, population = saved_sample(args.out, tag)
            if not chosen and args.sample > 0:  # the same seeded pick as the run made
                owner = {m: n for n in mine for m in modules_of(TARGETS[n][0], files)}

                def target_of(mutant: str, owner=owner) -> str | None:
                    m = NAME_RE.match(mutant)
                    return owner.get(module_file(m.group("module"), files)) if m else None
                chosen, population = pick(mine, work, target_of, args.sample, args.seed)
            runs += collect(mine, work, args.out, files, chosen, population)
        elif args.retest:
            runs += retest(mine, work, args.out, args.jobs, files)
        else:
            runs += run_targets(mine, args.work, args.out, args.jobs, files, args.sample, args.seed)
    write_summary(args.out, runs)
    print(f"summary: {args.out / 'summary.md'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
