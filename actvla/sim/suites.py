"""Suite registry: LIBERO benchmark suites by name, or any directory of BDDL files."""
from __future__ import annotations

import re
from functools import lru_cache
from pathlib import Path

import numpy as np

from actvla.benchmarks import PACKAGED_SUITES, init_file
from actvla.files import write_atomic
from actvla.sim import headless  # noqa: F401  (sets MUJOCO_GL before libero imports robosuite)
from schemas.suite import RejectedFile, SuiteSpec, TaskSpec

BASE_SUITES = ("libero_goal", "libero_spatial")
# LIBERO's own suites: a BDDL file named as one of their tasks is that task, with LIBERO's instruction.
LIBERO_SUITES = ("libero_goal", "libero_spatial", "libero_object", "libero_10", "libero_90")
# LIBERO evaluation budgets (OpenVLA/openpi protocol), counted after the settle steps.
STEP_BUDGETS = {"libero_goal": 300, "libero_spatial": 220, "libero_object": 280, "libero_10": 520}
DEFAULT_STEP_BUDGET = 300
_LANGUAGE = re.compile(r"\(:language\s+([^)]*)\)", re.IGNORECASE)


def libero_benchmark():
    """LIBERO's benchmark module, whose "[info] Applying task order ..." prints (one per suite a registry
    lookup instantiates) become records of the "libero" logger (actvla.console: the log file, not the console)."""
    from libero.libero import benchmark

    from actvla.console import route_prints

    return route_prints(benchmark, "libero")


def step_budget_for(suite_name: str) -> int:
    """Budget of a suite; an OOD suite inherits its base suite's ('libero_goal_ood' → goal)."""
    for base, budget in STEP_BUDGETS.items():
        if suite_name == base or suite_name.startswith(base + "_"):
            return budget
    return DEFAULT_STEP_BUDGET


@lru_cache(maxsize=None)
def load_suite(name_or_dir: str) -> SuiteSpec:
    """A LIBERO benchmark name ('libero_goal'), a packaged suite ('libero_goal_ood') or a directory of BDDL files."""
    path = Path(name_or_dir)
    if path.is_dir():
        return _suite_from_dir(path)
    if name_or_dir in PACKAGED_SUITES:
        return _suite_from_dir(PACKAGED_SUITES[name_or_dir]).model_copy(update={"kind": "packaged"})
    from libero.libero import get_libero_path

    benchmark = libero_benchmark()

    registry = benchmark.get_benchmark_dict()
    if name_or_dir not in registry:
        known = ", ".join((*BASE_SUITES, *PACKAGED_SUITES))
        raise ValueError(
            f"unknown suite {name_or_dir!r}: give a LIBERO suite name ({known}, …) "
            "or a directory that holds .bddl files"
        )
    bench = registry[name_or_dir]()
    bddl_root = Path(get_libero_path("bddl_files"))
    init_root = Path(get_libero_path("init_states"))
    budget = step_budget_for(name_or_dir)
    tasks = []
    for i in range(bench.n_tasks):
        t = bench.get_task(i)
        init = _existing_init_file(init_root / t.problem_folder / t.init_states_file)
        tasks.append(
            TaskSpec(
                suite=name_or_dir,
                name=t.name,
                instruction=_libero_instruction(t.language),
                bddl_path=(bddl_root / t.problem_folder / t.bddl_file).resolve(),
                init_states_path=init,
                step_budget=budget,
                index=i,
            )
        )
    return SuiteSpec(name=name_or_dir, kind="libero", source=name_or_dir, step_budget=budget, tasks=tuple(tasks))


def _existing_init_file(path: Path) -> Path | None:
    """The shipped init-state file: libero-pro ships `<task>.pruned_init.npz`, upstream `<task>.pruned_init`."""
    for candidate in (path.with_name(path.name + ".npz"), path):
        if candidate.exists():
            return candidate.resolve()
    return None


def _suite_from_dir(path: Path) -> SuiteSpec:
    """Every valid BDDL file of `path` as a task; the others in `rejected` with their reason, so
    one bad file does not hide the good ones (a directory with no valid file is refused)."""
    files = sorted(path.glob("*.bddl"))
    if not files:
        raise ValueError(f"suite directory {path} holds no .bddl files")
    problems = {f: bddl_file_problem(f) for f in files}
    rejected = tuple(RejectedFile(path=f.resolve(), reason=p) for f, p in problems.items() if p)
    good = [f for f, p in problems.items() if p is None]
    if not good:
        reasons = "\n  ".join(r.reason for r in rejected)
        raise ValueError(f"suite directory {path} holds no valid BDDL file; fix these:\n  {reasons}")
    name = path.resolve().name
    budget = step_budget_for(name)
    tasks = []
    for i, f in enumerate(good):
        init = init_file(f)
        tasks.append(
            TaskSpec(
                suite=name,
                name=f.stem,
                instruction=libero_task_names().get(f.name) or read_instruction(f),
                bddl_path=f.resolve(),
                init_states_path=init.resolve() if init.is_file() else None,
                step_budget=budget,
                index=i,
            )
        )
    return SuiteSpec(name=name, kind="bddl_dir", source=str(path.resolve()), step_budget=budget, tasks=tuple(tasks),
                     rejected=rejected)


def report_bddl_files(suites: list[str], *, strict: bool = False) -> None:
    """Print the verdict on every file of each BDDL-directory suite; `strict` refuses a directory
    with a file left out (before any stage records anything)."""
    for name in suites:
        suite = load_suite(str(name))
        if suite.kind != "bddl_dir":
            continue
        print(f"suite {suite.name} ({suite.source}): {len(suite.tasks)} of "
              f"{len(suite.tasks) + len(suite.rejected)} BDDL files valid")
        print("\n".join("  " + line for line in suite.file_verdicts()), flush=True)
        if strict and suite.rejected:
            reasons = "\n  ".join(r.reason for r in suite.rejected)
            raise ValueError(f"--strict: {len(suite.rejected)} BDDL file(s) of {name} are not LIBERO tasks; fix or "
                             f"remove them, or drop --strict to go on with the valid ones:\n  {reasons}")


def bddl_file_problem(bddl_file: Path) -> str | None:
    """Why a file is not a LIBERO task (unparsable, or a type LIBERO does not know), naming the file; None if it is."""
    from actvla.compose.bddl import parse_bddl_file  # imported here: actvla.compose imports this module

    try:
        parse_bddl_file(bddl_file)
    except ValueError as exc:
        return str(exc)
    return None


@lru_cache(maxsize=1)
def libero_task_names() -> dict[str, str]:
    """BDDL file name → instruction of LIBERO's tasks: the one rule for a task's instruction.

    LIBERO names a task by its file name, and the file's (:language) often says otherwise
    ("put the cream cheese in the bowl" has "… on the bowl"), so a copy of a LIBERO file in a
    directory keeps LIBERO's instruction and `subset` never renames a task.
    """
    benchmark = libero_benchmark()

    registry = benchmark.get_benchmark_dict()
    names = {}
    for suite in LIBERO_SUITES:
        bench = registry[suite]()
        for i in range(bench.n_tasks):
            t = bench.get_task(i)
            names[t.bddl_file] = _libero_instruction(t.language)
    return names


def _libero_instruction(language: str) -> str:
    return " ".join(language.split()).lower()


def write_subset(source: str, names: list[str], out: Path) -> SuiteSpec:
    """A suite of the named tasks of `source`, as a BDDL directory `out` (its name is the suite's).

    For suites whose scenes repeat instructions (libero_90): one scene per instruction, picked
    by BDDL name, so the factory's instruction-keyed episodes stay unambiguous. Rewriting the
    same subset is a no-op; a directory holding other files is refused.
    """
    suite = load_suite(source)
    tasks = [suite.task(n) for n in names]
    by_instruction: dict[str, str] = {}
    for t in tasks:
        if by_instruction.setdefault(t.instruction, t.name) != t.name:
            raise ValueError(f"{by_instruction[t.instruction]} and {t.name} share the instruction {t.instruction!r}; keep one")
    out = Path(out)
    wanted = {t.bddl_path.name: t.bddl_path.read_text() for t in tasks}
    present = {f.name: f.read_text() for f in out.glob("*.bddl")} if out.is_dir() else {}
    if present and present != wanted:
        raise ValueError(f"{out} already holds other BDDL files; write the subset to a new directory")
    for name, text in wanted.items():
        write_atomic(out / name, text)
    load_suite.cache_clear()
    return load_suite(str(out))


def read_instruction(bddl_file: Path) -> str:
    """The `(:language …)` field of a BDDL file, lower case."""
    text = Path(bddl_file).read_text()
    m = _LANGUAGE.search(text)
    if not m:
        raise ValueError(f"{bddl_file}: no (:language …) field; is this a LIBERO BDDL file?")
    return " ".join(m.group(1).split()).lower()


def load_init_states(task: TaskSpec) -> np.ndarray | None:
    """The task's shipped init states (N, state_dim), or None when placements are sampled."""
    if task.init_states_path is None:
        return None
    p = Path(task.init_states_path)
    if p.suffix == ".npz":  # ours hold `init_states` (and the seeds they were drawn at); libero-pro's one array
        with np.load(p) as z:
            return np.asarray(z["init_states" if "init_states" in z.files else z.files[0]])
    import torch  # the shipped .pruned_init files are torch zip archives of one numpy array

    return np.asarray(torch.load(p, weights_only=False))
