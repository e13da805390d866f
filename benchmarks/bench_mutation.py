"""Mutation score of the relocate env, the policy evaluation and the leaderboard aggregation (issue 20, item 5).

Usage: ``nice -n 19 .venv/bin/python benchmarks/bench_mutation.py [--modules relocate,rl,leaderboard]
[--max-mutants N] [--resume [--rerun-survivors]] [--report-only]`` (needs the `mutation` extra:
``pip install -e ".[mutation]"``; a benchmark, not part of CI: 35 minutes measured on 2 shared cores).

Writes `leaderboards/mutation_score.{md,csv}` (atomically) from the per-module results of the last run of each
module (`runs/mutation/<module>.json`; the cosmic-ray session databases `runs/mutation/<module>.sqlite` can be
read with `cr-report`). Exit status 1 if a module scores under `TARGET_SHARE` or a surviving mutant has no entry
in `benchmarks/mutation_equivalent.toml` (the reason it cannot be killed). The mutants that survived a run without
the tests written for them (`--without-tests tests/test_mutation_killers.py --runs runs/mutation/without-added-tests`,
read back with `--compare`) and are killed now are listed with the test that kills them.

Tool: cosmic-ray, driven through its Python API (`commands.init`, `WorkDB`, `mutating.mutate_and_test`). It
mutates the file on disk and runs a test command, so the mutated file is the one imported, whatever the import
machinery. mutmut 3 was not used: it copies the tree into `mutants/` and relies on that copy being imported first,
but the editable install's package-dir mapping (`dhoi_bench.envs` -> `envs/`, `dhoi_bench.core` -> `core/`) is a
meta-path finder that sends those imports back to the unmutated files.

Where: never in this working tree (others may be running its tests meanwhile). Each module is mutated in a
snapshot of the working tree (`git ls-files -co --exclude-standard`) in a temporary directory, whose
`sitecustomize.py` (on PYTHONPATH) points the editable finder's mapping at the snapshot, in test subprocesses
too; before the baseline the script checks that the target module imports from the snapshot, and after the run
that the snapshot's copy is back to the original bytes and this tree's files are unchanged (checked by hash).
`DHOI_BENCH_TEST_CACHE` makes the env tests reuse one reference/CoACD cache, built by the unmutated baseline run
(the cached files come from `envs/tasks.py`, `envs/scene.py` and `retarget/`, none of which is mutated).

Scope (`TARGETS`): `envs/relocate.py` whole except `render`/`close` (offscreen GL, tested in subprocesses outside
the fast selection); in `dhoi_bench/rl.py` only `evaluate_policy` (rollouts and SR@10/5/3); in
`dhoi_bench/leaderboard.py` the policy aggregation (`aggregate_policy`, `aggregate_frame`, `order_tasks`,
`order_sources`, `_stats`, `_source_key`, `_task_key`, `_fmt_cell`, `policy_tables`) and the per-source reconstruction metric (`source_metric`). Every cosmic-ray core
operator is applied, except inside annotations (the three modules have `from __future__ import annotations`, so
no annotation is ever evaluated: `Path | None` -> `Path + None` cannot change behaviour; counted apart) and except
mutants that do not compile (cosmic-ray treats the `**` of `f(**kw)` and `{**d}` as a power operator). A module with
more in-scope mutants than its `max_mutants` is sampled deterministically: the mutants with the smallest sha1 of
their `mutant_key` (function, operator, line text, column), which does not move when unrelated lines are edited.

Score: share = (killed + timeout) / (killed + timeout + survived); a timeout (the tests ran past 3 x the baseline,
at least 30 s) counts as killed, as in cosmic-ray and mutmut. Equivalent survivors count against the share.
Mutants whose run raised inside the tool ("incompetent") are counted apart and left out of the share.
"""
from __future__ import annotations

import argparse
import ast
import contextlib
import csv
import dataclasses
import hashlib
import io
import json
import math
import os
import platform
import shlex
import shutil
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterator

ROOT = Path(__file__).resolve().parents[1]
RUNS = ROOT / "runs" / "mutation"
TARGET_SHARE = 0.80
PYTEST_ARGS = ("-x", "-q", "-p", "no:cacheprovider")


@dataclass(frozen=True)
class Target:
    """One module to mutate.

    Attributes:
        name: short name (CLI, file names); path: the file, relative to the repository root; module: its import name.
        functions: qualified names (`Class.method`) of the definitions in scope; None = the whole file.
        exclude: qualified names left out of a whole-file scope.
        tests: pytest node ids or files, in the order they run (`-x`: the likeliest fast killers first).
        max_mutants: deterministic sample size when the scope has more mutants.
    """

    name: str
    path: str
    module: str
    functions: tuple[str, ...] | None
    exclude: tuple[str, ...]
    tests: tuple[str, ...]
    max_mutants: int

    def __post_init__(self) -> None:
        if self.max_mutants < 1 or not self.tests:
            raise ValueError(f"Target {self.name}: max_mutants {self.max_mutants} < 1 or no tests")


ORACLE = "tests/test_reward_oracle.py"
TARGETS: dict[str, Target] = {t.name: t for t in (
    Target("relocate", "envs/relocate.py", "dhoi_bench.envs.relocate", None,
           ("RelocateEnv.render", "RelocateEnv.close"),
           (ORACLE, "tests/test_mutation_killers.py",
            "tests/test_envs.py::test_check_env[relocate_mug]",
            "tests/test_envs.py::test_reward_is_sum_of_terms_and_no_nan[relocate_mug]",
            "tests/test_envs.py::test_identical_rollouts_under_seed[relocate_mug]",
            "tests/test_envs.py::test_evaluation_runs_full_episode_and_training_can_terminate",
            "tests/test_envs.py::test_bad_sources_give_clear_errors"), 150),
    Target("rl", "dhoi_bench/rl.py", "dhoi_bench.rl", ("evaluate_policy",), (),
           (f"{ORACLE}::test_evaluate_policy_sr_thresholds_on_final_step_distances",
            "tests/test_mutation_killers.py",
            f"{ORACLE}::test_evaluate_policy_sr_on_real_env_with_scripted_final_states"), 1000),
    Target("leaderboard", "dhoi_bench/leaderboard.py", "dhoi_bench.leaderboard",
           ("aggregate_policy", "aggregate_frame", "order_tasks", "order_sources", "_stats", "_source_key", "_task_key",
            "_fmt_cell", "policy_tables", "source_metric"),
           (), ("tests/test_leaderboard_aggregation.py", "tests/test_mutation_killers.py",
                "tests/test_leaderboard.py"), 1000),
)}

EQUIVALENT_FILE = ROOT / "benchmarks" / "mutation_equivalent.toml"


def equivalent_reasons() -> dict[str, str]:
    """mutant_key -> why that surviving mutant cannot change observable behaviour (`EQUIVALENT_FILE`)."""
    import tomllib

    if not EQUIVALENT_FILE.is_file():
        return {}
    with open(EQUIVALENT_FILE, "rb") as f:
        return {key: entry["reason"] for module in tomllib.load(f).values() for key, entry in module.items()}


# ------------------------------------------------------------------------------------------------ scope
def definitions(source: str) -> list[tuple[str, int, int]]:
    """(qualified name, first line, last line) of every function and class, decorators included, outermost first."""
    out: list[tuple[str, int, int]] = []

    def visit(node: ast.AST, prefix: str) -> None:
        for child in ast.iter_child_nodes(node):
            if isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
                name = f"{prefix}{child.name}"
                first = min([child.lineno] + [d.lineno for d in child.decorator_list])
                out.append((name, first, child.end_lineno or child.lineno))
                visit(child, f"{name}.")

    visit(ast.parse(source), "")
    return out


def annotation_spans(source: str) -> list[tuple[tuple[int, int], tuple[int, int]]]:
    """((line, col), (end line, end col)) of every annotation, if the module has `from __future__ import annotations`
    (PEP 563: then no annotation is ever evaluated, and a mutant inside one cannot change behaviour); else []."""
    tree = ast.parse(source)
    future = [a.name for n in tree.body if isinstance(n, ast.ImportFrom) and n.module == "__future__" for a in n.names]
    if "annotations" not in future:
        return []
    anns: list[ast.expr | None] = []
    for node in ast.walk(tree):
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
            a = node.args
            anns += [arg.annotation for arg in (*a.posonlyargs, *a.args, *a.kwonlyargs, a.vararg, a.kwarg) if arg]
            anns.append(node.returns)
        elif isinstance(node, ast.AnnAssign):
            anns.append(node.annotation)
    return [((n.lineno, n.col_offset), (n.end_lineno or n.lineno, n.end_col_offset or 0))
            for n in anns if n is not None]


def enclosing(defs: list[tuple[str, int, int]], line: int) -> str:
    """The innermost definition holding `line` ("<module>" if none)."""
    best = "<module>"
    for name, first, last in defs:
        if first <= line <= last:
            best = name  # outermost first: a later hit is nested inside the earlier one
    return best


def in_scope(target: Target, defs: list[tuple[str, int, int]], line: int) -> bool:
    name = enclosing(defs, line)
    under = lambda names: any(name == n or name.startswith(n + ".") for n in names)  # noqa: E731
    return under(target.functions) if target.functions is not None else not under(target.exclude)


def mutant_site(function: str, operator: str, line_text: str, col: int) -> tuple[str, str, str, int]:
    """What a mutant changes, independent of where the line is: (function, operator, line text, column in it)."""
    stripped = line_text.strip()
    return function, operator, stripped, col - (len(line_text) - len(line_text.lstrip()))


def mutant_key(target: Target, site: tuple[str, str, str, int], nth: int) -> str:
    """10 hex digits naming a mutant (`nth` tells apart identical sites), stable when other lines move."""
    return hashlib.sha1("|".join(map(str, (target.path, *site, nth))).encode()).hexdigest()[:10]


# --------------------------------------------------------------------------------------------- snapshot
def editable_mapping() -> dict[str, str]:
    """The package -> directory mapping of the editable install of dhoi_bench (setuptools' meta-path finder)."""
    import dhoi_bench  # noqa: F401  (the .pth has installed the finder; importing proves the install works)

    for name, mod in sys.modules.items():
        mapping = getattr(mod, "MAPPING", None)
        if name.startswith("__editable__") and isinstance(mapping, dict) and "dhoi_bench" in mapping:
            return dict(mapping)
    raise SystemExit("bench_mutation: dhoi_bench is not an editable install (`pip install -e .`): a snapshot's "
                     "mutated files would not be the ones imported")


SITECUSTOMIZE = '''"""Written by benchmarks/bench_mutation.py: the editable dhoi_bench imports from this snapshot."""
import sys

MAPPING = {mapping!r}
for _mod in list(sys.modules.values()):
    _m = getattr(_mod, "MAPPING", None)
    if getattr(_mod, "__name__", "").startswith("__editable__") and isinstance(_m, dict) and "dhoi_bench" in _m:
        _m.update(MAPPING)
'''


def make_snapshot(dst: Path) -> Path:
    """Copy the working tree's files (tracked and untracked, not ignored) to `dst`; returns the sitecustomize dir."""
    files = subprocess.run(["git", "ls-files", "-co", "--exclude-standard", "-z"], cwd=ROOT, check=True,
                           capture_output=True).stdout.decode().split("\0")
    for rel in filter(None, files):
        src = ROOT / rel
        if src.is_file():
            (dst / rel).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(src, dst / rel)
    mapping = {}
    for pkg, path in editable_mapping().items():
        try:
            mapping[pkg] = str(dst / Path(path).resolve().relative_to(ROOT))
        except ValueError:
            raise SystemExit(f"bench_mutation: the editable install maps {pkg} to {path}, outside {ROOT}") from None
    boot = dst / ".mutation_boot"
    boot.mkdir()
    (boot / "sitecustomize.py").write_text(SITECUSTOMIZE.format(mapping=mapping))
    return boot


@contextlib.contextmanager
def snapshot_env(snap: Path, boot: Path) -> Iterator[None]:
    """cwd = the snapshot and the environment its test runs see (cosmic-ray passes os.environ on)."""
    saved_env, saved_cwd = dict(os.environ), os.getcwd()
    os.environ.update({"PYTHONPATH": os.pathsep.join(filter(None, [str(boot), os.environ.get("PYTHONPATH")])),
                       "DHOI_BENCH_TEST_CACHE": str(snap / ".dhoi-test-cache"), "OMP_NUM_THREADS": "2",
                       "MPLBACKEND": "Agg", "PYTHONDONTWRITEBYTECODE": "1"})
    os.chdir(snap)
    try:
        yield
    finally:
        os.chdir(saved_cwd)
        os.environ.clear()
        os.environ.update(saved_env)


def sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


# ------------------------------------------------------------------------------------------------- run
def test_command(target: Target) -> str:
    return shlex.join([sys.executable, "-m", "pytest", *PYTEST_ARGS, *target.tests])


def shown_command(target: Target) -> str:
    return shlex.join(["python", "-m", "pytest", *PYTEST_ARGS, *target.tests])


def outcome(result) -> str:
    """killed / timeout / survived / incompetent / not-applied of a cosmic-ray WorkResult."""
    from cosmic_ray.work_item import TestOutcome, WorkerOutcome

    if result.worker_outcome == WorkerOutcome.NO_TEST:
        return "not-applied"
    if result.worker_outcome != WorkerOutcome.NORMAL or result.test_outcome == TestOutcome.INCOMPETENT:
        return "incompetent"
    if result.test_outcome == TestOutcome.SURVIVED:
        return "survived"
    return "timeout" if result.output == "timeout" else "killed"


def first_failure(result) -> str:
    """The first failing test of a killed mutant's run (pytest's `FAILED` / `ERROR` summary lines), "" if none."""
    if result.output == "timeout":
        return "timeout"
    for line in (result.output or "").splitlines():
        if line.startswith(("FAILED ", "ERROR ")):
            return line.split()[1]
    return ""


def short_diff(diff: str | None) -> str:
    """`old` -> `new` lines of a unified diff."""
    if not diff:
        return ""
    lines = diff.splitlines()
    old = [ln[1:].strip() for ln in lines if ln.startswith("-") and not ln.startswith("---")]
    new = [ln[1:].strip() for ln in lines if ln.startswith("+") and not ln.startswith("+++")]
    return " / ".join(old) + "  ->  " + " / ".join(new)


def check_imports_snapshot(target: Target) -> None:
    """Fail unless `target.module` imports from the snapshot's file (cwd) under the environment of the test runs."""
    probe = subprocess.run([sys.executable, "-c", f"import {target.module} as m; print(m.__file__)"],
                           capture_output=True, text=True, env=os.environ)
    got = probe.stdout.strip()
    if not got or Path(got).resolve() != Path(target.path).resolve():
        raise SystemExit(f"bench_mutation: {target.module} imports from {got or probe.stderr[-500:]}, not from the "
                         f"snapshot's {Path(target.path).resolve()}")


def baseline(target: Target) -> float:
    """Seconds of the unmutated test run (the second of two: the first fills the test cache); fails if it fails."""
    from cosmic_ray.testing import run_tests
    from cosmic_ray.work_item import TestOutcome

    print(f"[{target.name}] baseline: {shown_command(target)}", flush=True)
    for attempt in ("warm-up", "timed"):
        t0 = time.perf_counter()
        got, output = run_tests(test_command(target), 1800)
        if got != TestOutcome.SURVIVED:
            raise SystemExit(f"bench_mutation: the unmutated tests of {target.name} fail ({attempt} run):\n"
                             f"{output[-3000:]}")
    return time.perf_counter() - t0


def choose_mutants(target: Target, db, source: str, max_mutants: int) -> dict[str, Any]:
    """Fill the session `db` with every mutant of the file, then mark as skipped those outside the scope, inside an
    annotation or not in the sample; returns {"all", "annotations", "in_scope", "keys": {job id: mutant key}}."""
    from cosmic_ray.commands import init
    from cosmic_ray.work_item import WorkerOutcome, WorkResult

    init([Path(target.path)], db, {})
    lines, defs, spans = source.splitlines(), definitions(source), annotation_spans(source)
    keyed: list[tuple[str, str, bool, bool]] = []  # (job id, key, in the scope, inside an annotation)
    seen: dict[tuple, int] = {}
    for item in db.work_items:
        pos = tuple(item.mutations[0].start_pos)
        site = mutant_site(enclosing(defs, pos[0]), item.mutations[0].operator_name, lines[pos[0] - 1], pos[1])
        nth = seen[site] = seen.get(site, -1) + 1
        keyed.append((item.job_id, mutant_key(target, site, nth), in_scope(target, defs, pos[0]),
                      any(a <= pos < b for a, b in spans)))
    scoped = [(job, key) for job, key, scope, ann in keyed if scope and not ann]
    items = {item.job_id: item for item in db.work_items}
    chosen: set[str] = set()
    broken = 0  # drawn mutants whose code does not compile (cosmic-ray turns `**` unpacking into `>>`, ...)
    for job, key in sorted(scoped, key=lambda jk: hashlib.sha1(jk[1].encode()).hexdigest()):
        if len(chosen) == max_mutants:
            break
        if compiles(source, items[job].mutations[0]):
            chosen.add(key)
        else:
            broken += 1
    db.set_multiple_results([job for job, key, _, _ in keyed if key not in chosen],
                            WorkResult(worker_outcome=WorkerOutcome.SKIPPED, output="not in the scope or the sample"))
    return {"all": len(keyed), "annotations": sum(scope and ann for _, _, scope, ann in keyed), "broken": broken,
            "in_scope": len(scoped) - broken,  # sampled: the undrawn ones are not compile-checked
            "keys": {job: key for job, key, _, _ in keyed if key in chosen}}


def compiles(source: str, mutation) -> bool:
    """Whether the source with `mutation` applied is valid Python."""
    import warnings

    import cosmic_ray.plugins
    from cosmic_ray.mutating import mutate_code

    operator = cosmic_ray.plugins.get_operator(mutation.operator_name)(**mutation.operator_args)
    code = mutate_code(source, operator, mutation.occurrence)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", SyntaxWarning)  # `x is "literal"` mutants compile, with a warning
        try:
            compile(code, "<mutant>", "exec")
        except SyntaxError:
            return False
    return True


def execute(target: Target, db, keys: dict[str, str], todo: list, timeout: float) -> None:
    """Test each work item of `todo` (cwd = the snapshot), recording results in `db`, with a progress line each."""
    from cosmic_ray.mutating import mutate_and_test

    path = Path(target.path)
    original, defs = path.read_bytes(), definitions(path.read_text())
    counts = {"killed": 0, "timeout": 0, "survived": 0}
    t_loop = time.perf_counter()
    for i, item in enumerate(todo, 1):
        m = item.mutations[0]
        t0 = time.perf_counter()
        res = mutate_and_test(item.mutations, test_command(target), timeout)
        db.set_result(item.job_id, res)
        if path.read_bytes() != original:  # cosmic-ray restores the file; never go on from a mutated one
            raise SystemExit(f"bench_mutation: {path} was not restored after mutant {keys[item.job_id]}")
        got = outcome(res)
        counts[got] = counts.get(got, 0) + 1
        eta = (time.perf_counter() - t_loop) / i * (len(todo) - i) / 60.0
        print(f"[{target.name} {i}/{len(todo)}] {got:<9} {enclosing(defs, m.start_pos[0])}:{m.start_pos[0]} "
              f"{m.operator_name.removeprefix('core/')} ({time.perf_counter() - t0:.1f} s) | "
              + " ".join(f"{k} {v}" for k, v in counts.items()) + f" | eta {eta:.0f} min", flush=True)


def run_target(target: Target, runs: Path, max_mutants: int, resume: bool, rerun_survivors: bool) -> dict[str, Any]:
    """Mutate `target` in the snapshot (cwd) and test the chosen mutants; returns the module's result record."""
    from cosmic_ray.work_db import WorkDB, use_db

    path = Path(target.path)
    source, original = path.read_text(), path.read_bytes()
    defs = definitions(source)
    runs.mkdir(parents=True, exist_ok=True)
    meta_path = runs / f"{target.name}.keys.json"
    t_start = time.perf_counter()
    check_imports_snapshot(target)
    baseline_s = baseline(target)
    timeout = max(30.0, 3.0 * baseline_s)
    print(f"[{target.name}] baseline {baseline_s:.1f} s, timeout per mutant {timeout:.0f} s", flush=True)
    try:
        with use_db(str(runs / f"{target.name}.sqlite"), WorkDB.Mode.create) as db:
            if not (resume and db.num_work_items and meta_path.is_file()):
                meta_path.write_text(json.dumps(choose_mutants(target, db, source, max_mutants)))
            meta = json.loads(meta_path.read_text())
            keys: dict[str, str] = meta["keys"]
            todo = list(db.pending_work_items)
            if rerun_survivors:
                todo += [item for item, res in db.completed_work_items
                         if item.job_id in keys and outcome(res) == "survived"]
            todo.sort(key=lambda item: hashlib.sha1(keys[item.job_id].encode()).hexdigest())
            execute(target, db, keys, todo, timeout)
            mutants = [{"key": keys[item.job_id], "function": enclosing(defs, m.start_pos[0]), "line": m.start_pos[0],
                        "col": m.start_pos[1], "operator": m.operator_name.removeprefix("core/"),
                        "outcome": outcome(res), "diff": short_diff(res.diff), "failed": first_failure(res)}
                       for item, res in db.completed_work_items if item.job_id in keys for m in item.mutations]
    finally:
        if path.read_bytes() != original:
            path.write_bytes(original)
    mutants.sort(key=lambda r: (r["line"], r["col"], r["operator"]))
    return {"module": target.name, "path": target.path, "scope": scope_text(target), "in_scope": meta["in_scope"],
            "all_mutants": meta["all"], "annotation_mutants": meta["annotations"],
            "broken_mutants": meta["broken"], "max_mutants": max_mutants,
            "tests": shown_command(target), "baseline_s": round(baseline_s, 1), "timeout_s": round(timeout),
            "mutants": mutants, "runtime_s": round(time.perf_counter() - t_start, 1)}


def scope_text(target: Target) -> str:
    if target.functions is None:
        return "whole file except " + ", ".join(f"`{n}`" for n in target.exclude) if target.exclude else "whole file"
    return ", ".join(f"`{n}`" for n in target.functions)


# ---------------------------------------------------------------------------------------------- report
def summary(rec: dict[str, Any]) -> dict[str, Any]:
    n = {k: sum(m["outcome"] == k for m in rec["mutants"])
         for k in ("killed", "timeout", "survived", "incompetent", "not-applied")}
    scored = n["killed"] + n["timeout"] + n["survived"]
    share = (n["killed"] + n["timeout"]) / scored if scored else float("nan")
    # binomial standard error of the share (a sample stands for the whole scope)
    se = math.sqrt(share * (1 - share) / scored) if scored and len(rec["mutants"]) < rec["in_scope"] else 0.0
    return {**n, "tested": len(rec["mutants"]), "scored": scored, "share": share, "se": se}


def git_state() -> tuple[str, list[str]]:
    head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=ROOT, capture_output=True, text=True).stdout.strip()
    dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=all"], cwd=ROOT, capture_output=True,
                           text=True).stdout.splitlines()
    return head or "unknown", [ln[3:] for ln in dirty]


def md_code(text: str) -> str:
    """`text` as inline code inside a markdown table cell."""
    for a, b in (("&", "&amp;"), ("<", "&lt;"), (">", "&gt;"), ("|", "&#124;")):
        text = text.replace(a, b)
    return f"<code>{text}</code>"


def changed_region(diff: str, context: int = 28) -> str:
    """The part of a one-line mutation (`short_diff`) that differs, with `context` characters around it."""
    old, _, new = diff.partition("  ->  ")
    a = next((k for k in range(min(len(old), len(new))) if old[k] != new[k]), min(len(old), len(new)))
    b = next((k for k in range(1, min(len(old), len(new)) - a + 1) if old[-k] != new[-k]), 1) - 1
    cut = lambda t: ("…" if a > context else "") + t[max(0, a - context): len(t) - b + context] + (  # noqa: E731
        "…" if b > context else "")
    return f"{md_code(cut(old))} → {md_code(cut(new))}"


CSV_COLUMNS = ("module", "path", "scope", "mutants_in_scope", "left_out_annotations", "left_out_not_compiling",
               "mutants_tested", "killed", "timeout", "survived", "incompetent", "killed_share", "killed_share_se",
               "runtime_s", "commit", "dirty_files", "tests", "command")


def render_csv(records: list[dict[str, Any]]) -> str:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(CSV_COLUMNS)
    for rec in records:
        s = summary(rec)
        w.writerow([rec["module"], rec["path"], rec["scope"].replace("`", ""), rec["in_scope"],
                    rec["annotation_mutants"], rec.get("broken_mutants", 0), s["tested"], s["killed"], s["timeout"],
                    s["survived"], s["incompetent"], f"{s['share']:.4f}", f"{s['se']:.4f}", rec["runtime_s"],
                    rec["commit"], ";".join(rec["dirty"]), rec["tests"], rec["command"]])
    return buf.getvalue()


def render_md(records: list[dict[str, Any]], command: str) -> str:
    reasons = equivalent_reasons()
    md = ["# Mutation score (generated by `benchmarks/bench_mutation.py`, do not edit)\n",
          f"Reproduce: `{command}` (cosmic-ray {_version('cosmic-ray')}, every core operator, one change per mutant; "
          "tested in a snapshot of the working tree, never in it: see the script's docstring). Killed share = "
          f"(killed + timeout) / (killed + timeout + survived); target {TARGET_SHARE:.0%} per module. Machine: "
          f"{platform.machine()}, {os.cpu_count()} CPU cores visible (shared), Python {platform.python_version()}.\n",
          "| module | scope | mutants in scope | tested | killed | timeout | survived | incompetent | killed share | "
          "runtime [s] | commit |", "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---|"]
    for rec in records:
        s = summary(rec)
        sampled = s["tested"] < rec["in_scope"]
        share = f"{100 * s['share']:.1f} %" + (f" ± {100 * s['se']:.1f}" if sampled else "")
        commit = rec["commit"][:10] + (" + uncommitted changes" if rec["dirty"] else "")
        md.append(f"| `{rec['path']}` | {rec['scope']} | {rec['in_scope']} | {s['tested']}"
                  f"{' (sample)' if sampled else ''} | {s['killed']} | {s['timeout']} | {s['survived']} | "
                  f"{s['incompetent']} | {share} | {rec['runtime_s']:.0f} | `{commit}` |")
    md.append("\nLeft out of the scope counts: mutants inside annotations (never evaluated) and drawn mutants that do "
              "not compile: " + "; ".join(f"`{r['path']}` {r['annotation_mutants']} and {r.get('broken_mutants', 0)}"
                                         for r in records) + ". \"± x\": binomial standard error where the tested "
              "mutants are a deterministic sample of the scope (smallest sha1 of the mutant key). Timeout: 3 x the "
              "unmutated run, at least 30 s.\n")
    md.append("## Tests run per mutant\n")
    for rec in records:
        md.append(f"- `{rec['path']}` (unmutated run {rec['baseline_s']:.1f} s, timeout {rec['timeout_s']} s, "
                  f"{rec['runtime_s'] / 60:.0f} min in all): `{rec['tests']}`")
        if rec["dirty"]:
            md.append(f"  - uncommitted changes in the tree it ran on: {', '.join(f'`{f}`' for f in rec['dirty'])}")
    md.append("\n## Killed share by operator\n")
    for rec in records:
        fam: dict[str, list[int]] = {}
        for m in rec["mutants"]:
            if m["outcome"] in ("killed", "timeout", "survived"):
                f = fam.setdefault(m["operator"].split("_")[0], [0, 0])
                f[0] += m["outcome"] != "survived"
                f[1] += 1
        md.append(f"- `{rec['path']}`: " + ", ".join(f"{k} {a}/{b}" for k, (a, b) in sorted(fam.items())))
    md += ["\n## Surviving mutants\n", "| module | location | operator | mutation | key | why it survives |",
           "|---|---|---|---|---|---|"]
    for rec in records:
        for m in rec["mutants"]:
            if m["outcome"] == "survived":
                md.append(f"| {rec['module']} | `{rec['path']}:{m['line']}` ({m['function']}) | {m['operator']} | "
                          f"{changed_region(m['diff'])} | `{m['key']}` | {reasons.get(m['key'], '**not analysed**')} |")
    added = [(rec, m) for rec in records for m in rec["mutants"]
             if m["outcome"] in ("killed", "timeout") and m["key"] in rec.get("survived_before", {})]
    if added:
        md += ["\n## Mutants that survived without the tests added for them\n",
               "Survivors of a run before `tests/test_mutation_killers.py` and the `reference_at_2cm` case of "
               "`tests/test_reward_oracle.py::test_lift_term_conditions` existed "
               "(`runs/mutation/without-added-tests/`), killed in this run; the test named is the first that failed.\n",
               "| module | location | mutation | killed by |", "|---|---|---|---|"]
        for rec, m in added:
            md.append(f"| {rec['module']} | `{rec['path']}:{m['line']}` ({m['function']}) | "
                      f"{changed_region(m['diff'])} | `{m.get('failed') or m['outcome']}` |")
    return "\n".join(md) + "\n"


def _version(dist: str) -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version(dist)
    except PackageNotFoundError:
        return "?"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--modules", default=",".join(TARGETS), help=f"comma-separated, of {', '.join(TARGETS)}")
    ap.add_argument("--max-mutants", type=int, default=None, help="sample size per module (default: each target's)")
    ap.add_argument("--resume", action="store_true", help="go on with the pending mutants of the last session")
    ap.add_argument("--rerun-survivors", action="store_true", help="with --resume: test the survivors again")
    ap.add_argument("--out", default=str(ROOT / "leaderboards"))
    ap.add_argument("--runs", default=str(RUNS), help="session databases and per-module results")
    ap.add_argument("--without-tests", action="append", default=[], metavar="PATH",
                    help="leave this test file out of every selection (to see what the tests added for survivors kill)")
    ap.add_argument("--compare", default=str(RUNS / "without-added-tests"), metavar="DIR",
                    help="per-module results of a run with --without-tests: its survivors killed now are listed")
    ap.add_argument("--keep-snapshot", action="store_true")
    ap.add_argument("--report-only", action="store_true", help="only rewrite the tables from the stored results")
    args = ap.parse_args(argv)
    names = [n for n in args.modules.split(",") if n]
    unknown = sorted(set(names) - set(TARGETS))
    if unknown:
        ap.error(f"--modules: unknown {unknown}; expected some of {', '.join(TARGETS)}")
    try:
        import cosmic_ray  # noqa: F401
    except ImportError:
        raise SystemExit('bench_mutation: cosmic-ray is not installed; `pip install -e ".[mutation]"`') from None
    from dhoi_bench.core.files import atomic_write_bytes

    guarded = {p: sha256(ROOT / p) for p in (t.path for t in TARGETS.values())}
    t0 = time.perf_counter()
    runs = Path(args.runs)
    for name in [] if args.report_only else names:
        target = TARGETS[name]
        if args.without_tests:
            kept = tuple(t for t in target.tests if t.split("::")[0] not in args.without_tests)
            target = dataclasses.replace(target, tests=kept)
        snap = Path(tempfile.mkdtemp(prefix=f"dhoi-mutation-{name}-"))
        commit, dirty = git_state()  # of the tree the snapshot is taken from (others may commit meanwhile)
        try:
            boot = make_snapshot(snap)
            with snapshot_env(snap, boot):
                rec = run_target(target, runs, args.max_mutants or target.max_mutants, args.resume,
                                 args.rerun_survivors)
        finally:
            if not args.keep_snapshot:
                shutil.rmtree(snap, ignore_errors=True)
        relevant = {target.path, *(t.split("::")[0] for t in target.tests)}
        rec.update(commit=commit, dirty=sorted(f for f in dirty if f in relevant),
                   command=f"nice -n 19 .venv/bin/python benchmarks/bench_mutation.py --modules {name}")
        (runs / f"{name}.json").write_text(json.dumps(rec, indent=1))
        s = summary(rec)
        print(f"[{name}] {s['killed'] + s['timeout']}/{s['scored']} killed ({100 * s['share']:.1f} %), "
              f"{s['survived']} survived, {rec['runtime_s']:.0f} s", flush=True)
    changed = [p for p, h in guarded.items() if sha256(ROOT / p) != h]
    if changed:  # only another editor can have done this: the mutants ran in snapshots
        print(f"bench_mutation: WARNING {changed} changed in the working tree during the run (not by this script)")
    records = [json.loads((runs / f"{n}.json").read_text()) for n in TARGETS if (runs / f"{n}.json").is_file()]
    for rec in records:  # the survivors of the run without the added tests
        before = Path(args.compare) / f"{rec['module']}.json"
        if before.is_file() and before.resolve() != (runs / f"{rec['module']}.json").resolve():
            prev = json.loads(before.read_text())
            rec["survived_before"] = {m["key"]: m["diff"] for m in prev["mutants"] if m["outcome"] == "survived"}
    md = render_md(records, "nice -n 19 .venv/bin/python benchmarks/bench_mutation.py").encode()
    table = render_csv(records).encode()
    out = Path(args.out)
    atomic_write_bytes(out / "mutation_score.md", lambda f: f.write(md))
    atomic_write_bytes(out / "mutation_score.csv", lambda f: f.write(table))
    print(f"wrote {out / 'mutation_score.md'} and .csv in {time.perf_counter() - t0:.0f} s")
    failing = [r["module"] for r in records if not summary(r)["share"] >= TARGET_SHARE]
    unexplained = [m["key"] for r in records for m in r["mutants"] if m["outcome"] == "survived"
                   and m["key"] not in equivalent_reasons()]
    if failing or unexplained:
        print(f"bench_mutation: under {TARGET_SHARE:.0%}: {failing or 'none'}; survivors without a reason: "
              f"{len(unexplained)}")
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
