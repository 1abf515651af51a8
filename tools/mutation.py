"""Mutation testing of the core modules with mutmut: one module at a time, its unit tests only.

    python tools/mutation.py [MODULE ...] [--sample N] [--seed S] [--jobs J] [--out DIR]

MODULE is a path below (robot_agent/checkpoint.py) or its stem (checkpoint); default: all of
them, the small ones first. For each module the script copies the repository (the files git
knows, committed or not) to OUT/work/<stem>, writes a mutmut configuration there that mutates
that one module and runs only the module's unit tests (MODULES below), runs ``mutmut run`` and
reads ``mutmut results`` (``--resume`` continues an interrupted run there). With ``--sample N`` only N mutants, drawn with a seeded generator from
all of the module's mutants, are run (for the big modules on a loaded machine). It prints one
line per module and writes OUT/<stem>.json: the counts, the score (killed + timeouts over the
mutants run), the wall time and, for each surviving mutant, its diff (``mutmut show``).

Run it at low priority (tools/mutation.sh does: ``nice -n 19``). Needs the ``dev`` extra
(mutmut). Nothing here touches the network or the repository itself.
"""

from __future__ import annotations

import argparse
import json
import os
import random
import re
import shutil
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

# module -> the unit tests that exercise it (tests/unit only: no processes)
MODULES: dict[str, list[str]] = {
    "robot_agent/checkpoint.py": ["tests/unit/test_checkpoint_restore.py"],
    "robot_agent/models.py": ["tests/unit/test_models.py", "tests/unit/test_models_contract.py", "tests/unit/test_gating.py"],
    "merger/posterior.py": ["tests/unit/test_posterior.py", "tests/unit/test_posterior_contract.py"],
    "merger/fusion.py": ["tests/unit/test_fusion.py", "tests/unit/test_merge_consensus.py"],
    "merger/exchange.py": ["tests/unit/test_merge_consensus.py", "tests/unit/test_settle.py"],
    "fleetlib/config/checks.py": ["tests/unit/test_config.py"],
    "merger/align.py": ["tests/unit/test_align.py"],
    "robot_agent/detect.py": ["tests/unit/test_detect.py", "tests/unit/test_detect_fast_paths.py",
                              "tests/unit/test_detect_rules.py"],
    "robot_agent/seif.py": ["tests/unit/test_seif.py", "tests/unit/test_seif_fast_step.py"],
    "robot_agent/peer_feed.py": ["tests/unit/test_peer_feed.py"],
    "robot_agent/gating.py": ["tests/unit/test_gating.py"],
}
# every package is copied (so nothing is imported from an installed copy); one is mutated
PACKAGES = ["fleetlib", "robot_agent", "merger", "sim_server", "datasets", "fleet"]
# files the unit tests read besides the packages (mutmut copies only sources and tests/)
ALSO_COPY = ["fleet.toml", "README.md", "examples", "docs"]
LINE = re.compile(r"^\s+(\S+): (.+)$")


def _resolve(name: str) -> str:
    if name in MODULES:
        return name
    hits = [m for m in MODULES if Path(m).stem == name]
    if len(hits) != 1:
        raise SystemExit(f"tools/mutation.py: unknown module {name!r} (one of: {', '.join(MODULES)})")
    return hits[0]


def _copy_repo(work: Path) -> None:
    if work.exists():
        shutil.rmtree(work)
    files = subprocess.run(["git", "ls-files", "--cached", "--others", "--exclude-standard", "-z"], cwd=ROOT,
                           check=True, capture_output=True).stdout.decode().split("\0")
    for f in filter(None, files):
        src = ROOT / f
        if src.is_file() and not f.startswith(("runs/", "mutants/")):
            dst = work / f
            dst.parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(src, dst)


def _config(module: str, tests: list[str]) -> str:
    lines = ["[mutmut]", "source_paths ="] + [f"    {p}" for p in PACKAGES]
    lines += ["only_mutate =", f"    {module}", "pytest_add_cli_args_test_selection ="] + [f"    {t}" for t in tests]
    lines += ["also_copy ="] + [f"    {p}" for p in ALSO_COPY]
    lines += ["pytest_add_cli_args =", "    -p", "    no:cacheprovider", "use_git_change_detection = false"]
    return "\n".join(lines) + "\n"


def _env() -> dict:
    env = dict(os.environ)
    env.pop("PYTHONPATH", None)       # mutmut puts its mutants/ copy first on the path
    env["PYTHONDONTWRITEBYTECODE"] = "1"
    return env


def _mutmut(work: Path, *args: str, check: bool = True, log=None) -> subprocess.CompletedProcess:
    r = subprocess.run(["mutmut", *args], cwd=work, env=_env(), capture_output=True, text=True)
    if log is not None:
        log.write(f"$ mutmut {' '.join(args[:6])}{' ...' if len(args) > 6 else ''}\n{r.stdout[-20000:]}\n{r.stderr[-5000:]}\n")
    if check and r.returncode != 0:
        raise RuntimeError(f"mutmut {args[0]} failed ({r.returncode}) in {work}:\n{r.stdout[-3000:]}\n{r.stderr[-3000:]}")
    return r


def _results(work: Path, log=None) -> dict[str, str]:
    out = _mutmut(work, "results", "--all", "true", log=log).stdout
    return {m.group(1): m.group(2).strip() for line in out.splitlines() if (m := LINE.match(line))}


_DIFFS = """
import json, sys
from mutmut.mutation.diff_apply import find_mutant, get_diff_for_mutant
out = {}
for name in json.load(sys.stdin):
    try:
        out[name] = get_diff_for_mutant(name, path=find_mutant(name).path)
    except Exception as e:  # noqa: BLE001 - a diff is for reading, not for the score
        out[name] = f"(no diff: {e})"
print(json.dumps(out))
"""


def _diffs(work: Path, names: list[str]) -> dict[str, str]:
    """The diff of each mutant (what ``mutmut show`` prints), in one process."""
    if not names:
        return {}
    r = subprocess.run([sys.executable, "-c", _DIFFS], cwd=work, env=_env(), input=json.dumps(names),
                       capture_output=True, text=True)
    try:
        return json.loads(r.stdout.strip().splitlines()[-1])
    except (IndexError, json.JSONDecodeError):
        return {n: f"(no diff: {r.stderr[-500:]})" for n in names}


def run_module(module: str, out: Path, sample: int | None, seed: int, jobs: int, resume: bool = False) -> dict:
    stem = Path(module).stem
    work = out / "work" / stem
    t0 = time.monotonic()
    if not (resume and (work / "mutants").is_dir()):
        _copy_repo(work)
        (work / "setup.cfg").write_text(_config(module, MODULES[module]))
    with open(out / f"{stem}.log", "a" if resume else "w") as log:
        if sample is None:
            _mutmut(work, "run", "--max-children", str(jobs), log=log)
        else:
            # generate the mutants (and the test statistics) without running any, then a sample
            _mutmut(work, "run", "--max-children", str(jobs), "no-such-mutant", check=False, log=log)
            names = sorted(_results(work, log))
            chosen = sorted(random.Random(seed).sample(names, min(sample, len(names))))
            _mutmut(work, "run", "--max-children", str(jobs), *chosen, log=log)
        results = _results(work, log)
        if sample is not None:
            results = {k: v for k, v in results.items() if k in set(chosen)}
    counts: dict[str, int] = {}
    for status in results.values():
        counts[status] = counts.get(status, 0) + 1
    ran = sum(v for k, v in counts.items() if k not in ("not checked", "skipped"))
    killed = counts.get("killed", 0) + counts.get("timeout", 0)
    alive = sorted(n for n, st in results.items() if st not in ("killed", "timeout"))
    diffs = _diffs(work, alive)
    survivors = {n: {"status": results[n], "diff": diffs.get(n, "")} for n in alive}
    report = {
        "module": module, "tests": MODULES[module], "mutants_total": len(_results(work)) if sample else len(results),
        "sample": sample, "seed": seed if sample else None, "counts": counts, "ran": ran, "killed": killed,
        "score_percent": round(100.0 * killed / ran, 1) if ran else None,
        "wall_s": round(time.monotonic() - t0, 1), "survivors": survivors,
    }
    (out / f"{stem}.json").write_text(json.dumps(report, indent=2) + "\n")
    return report


def report(out: Path) -> int:
    """A markdown table of OUT/<stem>.json, in the order of MODULES."""
    rows = []
    for m in MODULES:
        f = out / f"{Path(m).stem}.json"
        if f.exists():
            r = json.loads(f.read_text())
            c = r["counts"]
            ran = f"{r['ran']}" + (f" of {r['mutants_total']} (sample, seed {r['seed']})" if r["sample"] else "")
            rows.append(f"| `{m}` | {r['mutants_total']} | {ran} | {r['killed']} | {c.get('survived', 0)} | "
                        f"{c.get('no tests', 0)} | {r['score_percent']} % | {r['wall_s']:.0f} s |")
    if not rows:
        print(f"tools/mutation.py: no results in {out}", file=sys.stderr)
        return 1
    print("| module | mutants | run | killed (incl. timeouts) | survived | no tests | score | time |")
    print("|---|---|---|---|---|---|---|---|")
    print("\n".join(rows))
    return 0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="tools/mutation.py", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("modules", nargs="*", help="modules (default: all, small ones first)")
    ap.add_argument("--sample", type=int, default=None, metavar="N", help="run N mutants drawn at random (seeded)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--jobs", type=int, default=1, help="mutants run in parallel (default 1)")
    ap.add_argument("--out", default=str(ROOT / "runs" / "mutation"), help="where results go (default runs/mutation)")
    ap.add_argument("--resume", action="store_true",
                    help="continue an interrupted run in OUT/work/<stem> (mutants already run keep their result)")
    ap.add_argument("--report", action="store_true",
                    help="print a markdown table of the results already in OUT and exit (runs nothing)")
    args = ap.parse_args(argv)
    if args.report:
        return report(Path(args.out))
    if shutil.which("mutmut") is None:
        print("tools/mutation.py: mutmut is not installed (pip install -e .[dev])", file=sys.stderr)
        return 2
    if args.sample is not None and args.sample < 1:
        print("tools/mutation.py: --sample must be >= 1", file=sys.stderr)
        return 2
    mods = [_resolve(m) for m in args.modules] or list(MODULES)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    print(f"{'module':28} {'mutants':>7} {'ran':>5} {'killed':>6} {'survived':>8} {'no tests':>8} {'score':>6} {'time':>8}")
    rc = 0
    for m in mods:
        try:
            r = run_module(m, out, args.sample, args.seed, args.jobs, args.resume)
        except RuntimeError as e:
            print(f"{m:28} failed: {e}", file=sys.stderr)
            rc = 1
            continue
        c = r["counts"]
        score = "-" if r["score_percent"] is None else f"{r['score_percent']:.1f}%"
        ran = f"{r['ran']}" + (" (sample)" if r["sample"] else "")
        print(f"{m:28} {r['mutants_total']:>7} {ran:>5} {r['killed']:>6} {c.get('survived', 0):>8} "
              f"{c.get('no tests', 0):>8} {score:>6} {r['wall_s']:>7.0f}s", flush=True)
    return rc


if __name__ == "__main__":
    sys.exit(main())
