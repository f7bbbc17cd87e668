#!/usr/bin/env python3
"""Mutation testing of Kardan's core modules with mutmut (slow: run by hand, not in CI).

    .venv/bin/python scripts/mutation.py                    # every target, one after the other
    .venv/bin/python scripts/mutation.py gains controller   # some targets
    .venv/bin/python scripts/mutation.py --list             # targets, their modules and tests

Each target is mutated in its own scratch copy of the work tree (the files git tracks plus
untracked ones it does not ignore, as they are on disk), whose pyproject.toml gets a
``[tool.mutmut]`` section that mutates only the target's modules and selects only the
tests relevant to them; mutmut then runs, for each mutant, only the selected tests that
reach the mutated function.  Everything runs under ``nice -n 19`` with one mutant at a
time by default (``--jobs``), so a shared machine stays usable.

Results go to ``--out`` (default ``build/mutation``): ``summary.md`` with the kill rate per
module (killed + timeout over all mutants; "no tests" counts as not killed) and
``<target>-survivors.txt`` with the diff of every mutant that survived.
"""

from __future__ import annotations

import argparse
import fnmatch
import json
import os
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
                  ["tests/plant/test_fw_blocks.py", "tests/integration/test_uart_closed_loop.py"]),
    "controller": (["plant/controller.py"],
                   ["tests/plant/test_controller.py", "tests/plant/test_fw_blocks.py",
                    "tests/plant/test_fw_commands.py"]),
    "metrics": (["app/core/metrics.py"],
                ["tests/app/core/test_metrics.py", "tests/app/core/test_experiments.py"]),
    "gains": (["app/core/gains.py"],
              ["tests/app/core/test_gains_model.py", "tests/app/core/test_session.py",
               "tests/app/qt/test_qt_gains.py"]),
    "recorder": (["app/core/recording.py", "app/core/kdlog.py"],
                 ["tests/app/core/test_recording.py", "tests/app/core/test_replay.py"]),
}

#: pytest options of every mutant run: file order (a mutant's verdict must not depend on a
#: shuffle), stop at the first failure (a killed mutant needs no more tests), no pytest-timeout
#: (mutmut times each mutant itself; the first run in a fresh copy JIT-compiles the plant's
#: numba kernels, minutes on a loaded machine)
PYTEST_ARGS = ["-p", "no:randomly", "-p", "no:cacheprovider", "-p", "no:timeout", "-x", "-q"]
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


def prepare(work: Path, tree: Path, modules: list[str], tests: list[str]) -> None:
    """A scratch copy of the snapshot with a [tool.mutmut] section for one target."""
    if work.exists():
        shutil.rmtree(work)
    shutil.copytree(tree, work)
    with (work / "pyproject.toml").open("a") as fh:
        fh.write("\n[tool.mutmut]\n"
                 f"source_paths = {toml_list(['app', 'plant', 'protocol'])}\n"
                 f"only_mutate = {toml_list(modules)}\n"
                 f"also_copy = {toml_list(ALSO_COPY)}\n"
                 f"pytest_add_cli_args_test_selection = {toml_list(tests)}\n"
                 f"pytest_add_cli_args = {toml_list(PYTEST_ARGS)}\n")


def mutmut(work: Path, *args: str, log: Path | None = None) -> str:
    """Run mutmut in ``work``; its output goes to ``log`` if given (a long run), else is returned."""
    cmd = ["nice", "-n", "19", sys.executable, "-m", "mutmut", *args]
    env = dict(os.environ, QT_QPA_PLATFORM="offscreen", PYTHONDONTWRITEBYTECODE="1")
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


def tally(results: str) -> dict[str, dict[str, int]]:
    """``mutmut results --all true`` -> {module: {status: count}}."""
    per: dict[str, dict[str, int]] = {}
    for line in results.splitlines():
        name, sep, status = line.strip().rpartition(": ")
        m = NAME_RE.match(name) if sep else None
        if m:
            counts = per.setdefault(m.group("module"), {})
            counts[status] = counts.get(status, 0) + 1
    return per


def kill_rate(counts: dict[str, int]) -> tuple[int, int]:
    total = sum(v for k, v in counts.items() if k != "skipped")
    return counts.get("killed", 0) + counts.get("timeout", 0), total


def run_target(name: str, work_root: Path, out: Path, jobs: int, files: list[str]) -> dict:
    """Mutate one target in its own copy of the snapshot ``work_root/tree``."""
    patterns, tests = TARGETS[name]
    modules = modules_of(patterns, files)
    tests = tests_of(tests, files)
    if not modules:
        raise SystemExit(f"mutation: target {name}: no module matches {patterns}")
    work = work_root / name
    prepare(work, work_root / "tree", modules, tests)
    t0 = time.monotonic()
    print(f"== {name}: {', '.join(modules)} <- {' '.join(tests)}", flush=True)
    mutmut(work, "run", "--max-children", str(jobs), log=out / f"{name}-run.log")
    results = mutmut(work, "results", "--all", "true")
    per = tally(results)
    survivors = [line.strip().rpartition(": ")[0] for line in results.splitlines()
                 if line.strip().endswith((": survived", ": no tests", ": suspicious"))]
    with (out / f"{name}-survivors.txt").open("w") as fh:
        for s in survivors:
            fh.write(mutmut(work, "show", s) + "\n")
    elapsed = time.monotonic() - t0
    for module, counts in sorted(per.items()):
        killed, total = kill_rate(counts)
        print(f"   {module}: {killed}/{total} killed ({100 * killed / max(total, 1):.1f} %) {counts}", flush=True)
    print(f"   {len(survivors)} not killed, {elapsed:.0f} s; diffs in {out / (name + '-survivors.txt')}", flush=True)
    return {"target": name, "modules": per, "seconds": round(elapsed), "tests": tests}


def write_summary(out: Path, runs: list[dict]) -> None:
    lines = ["| target | module | killed | mutants | kill rate | survived | no tests | timeout |",
             "|---|---|---|---|---|---|---|---|"]
    for r in runs:
        for module, counts in sorted(r["modules"].items()):
            killed, total = kill_rate(counts)
            lines.append(f"| {r['target']} | `{module}` | {killed} | {total} | {100 * killed / max(total, 1):.1f} % | "
                         f"{counts.get('survived', 0)} | {counts.get('no tests', 0)} | {counts.get('timeout', 0)} |")
    (out / "summary.md").write_text("\n".join(lines) + "\n")
    (out / "summary.json").write_text(json.dumps(runs, indent=2) + "\n")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("targets", nargs="*", help=f"targets (default: all): {', '.join(TARGETS)}")
    ap.add_argument("--list", action="store_true", help="show the targets and exit")
    ap.add_argument("--jobs", type=int, default=1, help="mutants run at once (default 1)")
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
    snapshot(args.work / "tree", files)
    runs = []
    for name in args.targets or list(TARGETS):
        runs.append(run_target(name, args.work, args.out, args.jobs, files))
        write_summary(args.out, runs)
    print(f"summary: {args.out / 'summary.md'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
