"""Declared compositions: an external table of ready-made OOD tasks (the format of
actvla/benchmarks/libero_ood/pairs.csv: OOD BDDL + base A + base B + λ).

A row that names an unknown base task, a missing or unparsable BDDL file or an
instruction outside the grammar becomes a recorded rejection; a table without the
required columns is refused outright.
"""
from __future__ import annotations

import csv
from dataclasses import dataclass
from pathlib import Path

from actvla.compose.bddl import BddlParseError, parse_bddl
from actvla.compose.grammar import InstructionGrammarError, normalize, parse_instruction
from actvla.sim.suites import load_suite
from schemas.compose import TaskRef

REQUIRED_COLUMNS = (
    "suite",
    "instruction",
    "bddl_file",
    "task_a_suite",
    "task_a_instruction",
    "task_b_suite",
    "task_b_instruction",
)
LAMBDA_COLUMN = "lambda_policy_queries"


@dataclass(frozen=True)
class DeclaredRow:
    """One table row; `text` is the BDDL to register, `rejection` why it cannot be."""

    line: int
    ood_suite: str
    instruction: str
    bddl_file: Path
    base_a: TaskRef
    base_b: TaskRef
    lambda_policy_queries: int | None
    text: str | None
    rejection: str | None


def read_declared_table(table: Path) -> list[DeclaredRow]:
    table = Path(table)
    if not table.is_file():
        raise FileNotFoundError(f"compositions table not found: {table} (give a pairs.csv file, or 'reference' for "
                                "the reference OOD tasks the package ships)")
    with table.open(newline="") as fh:
        reader = csv.DictReader(fh)
        missing = [c for c in REQUIRED_COLUMNS if c not in (reader.fieldnames or [])]
        if missing:
            raise ValueError(
                f"{table}: missing column(s) {', '.join(missing)}; a compositions table needs the header "
                f"{','.join((*REQUIRED_COLUMNS, LAMBDA_COLUMN))} ({LAMBDA_COLUMN} may be empty)"
            )
        return [_read_row(table.parent, line, row) for line, row in enumerate(reader, start=2)]


def _read_row(root: Path, line: int, row: dict[str, str]) -> DeclaredRow:
    get = lambda key: (row.get(key) or "").strip()  # noqa: E731
    base_a = TaskRef(suite=get("task_a_suite"), instruction=normalize(get("task_a_instruction")))
    base_b = TaskRef(suite=get("task_b_suite"), instruction=normalize(get("task_b_instruction")))
    bddl_file = (root / get("bddl_file")).resolve() if get("bddl_file") else root
    fields = dict(
        line=line,
        ood_suite=get("suite"),
        instruction=normalize(get("instruction")),
        bddl_file=bddl_file,
        base_a=base_a,
        base_b=base_b,
    )
    lam, lam_problem = _lambda(get(LAMBDA_COLUMN))
    text, problem = None, lam_problem or _row_problem(fields)
    if problem is None:
        text = bddl_file.read_text()
        problem = _bddl_problem(text, bddl_file, fields["instruction"])
    return DeclaredRow(**fields, lambda_policy_queries=lam, text=None if problem else text, rejection=problem)


def _lambda(value: str) -> tuple[int | None, str | None]:
    if not value:
        return None, None
    try:
        lam = int(value)
    except ValueError:
        return None, f"{LAMBDA_COLUMN} {value!r} is not a whole number of policy queries"
    return (lam, None) if lam >= 0 else (None, f"{LAMBDA_COLUMN} {lam} is negative")


def _row_problem(fields: dict) -> str | None:
    if not fields["ood_suite"] or not fields["instruction"]:
        return "row has an empty suite or instruction"
    for role in ("base_a", "base_b"):
        ref: TaskRef = fields[role]
        try:
            load_suite(ref.suite).task(ref.instruction)
        except ValueError as exc:
            first_line = str(exc).splitlines()[0]
            return f"unknown base task {role[-1].upper()} ({ref.suite}: {ref.instruction!r}): {first_line}"
    try:
        parse_instruction(fields["instruction"])
    except InstructionGrammarError as exc:
        return str(exc)
    if not fields["bddl_file"].is_file():
        return f"BDDL file not found: {fields['bddl_file']}"
    return None


def _bddl_problem(text: str, path: Path, instruction: str) -> str | None:
    try:
        scene = parse_bddl(text, source=str(path))
    except BddlParseError as exc:
        return str(exc)
    if normalize(scene.language) != instruction:
        return f"{path}: its (:language {scene.language}) differs from the table's instruction {instruction!r}"
    return None
