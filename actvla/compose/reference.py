"""Check automatic composition against the reference OOD tasks (the packaged actvla/benchmarks/libero_ood).

A reference row is a true re-pairing when its OOD goal moves base A's object to base B's
target; the others substitute a new object (or target) and can only enter through the
declared table. Each re-pairing
must be found among the valid enumerated compositions with the same base pair and an
equivalent instruction (grammar.equivalent).

    python -m actvla.compose.reference WORKSPACE [PAIRS_CSV]   # prints the markdown match table
"""
from __future__ import annotations

import csv
import sys
from dataclasses import dataclass
from pathlib import Path

from actvla.benchmarks import PAIRS_CSV
from actvla.compose.bddl import parse_bddl_file
from actvla.compose.grammar import equivalent, normalize
from actvla.sim.suites import load_suite
from schemas.compose import Composition, CompositionSource, CompositionVerdict

DEFAULT_PAIRS = PAIRS_CSV


@dataclass(frozen=True)
class ReferenceMatch:
    ood_suite: str
    instruction: str
    base_a: str
    base_b: str
    repairing: bool
    found: Composition | None


def match_reference(compositions: list[Composition], pairs_csv: Path = DEFAULT_PAIRS) -> list[ReferenceMatch]:
    enumerated = [
        c for c in compositions if c.source is CompositionSource.ENUMERATED and c.verdict is CompositionVerdict.VALID
    ]
    out = []
    with Path(pairs_csv).open(newline="") as fh:
        for row in csv.DictReader(fh):
            a = (row["task_a_suite"], normalize(row["task_a_instruction"]))
            b = (row["task_b_suite"], normalize(row["task_b_instruction"]))
            found = next(
                (
                    c
                    for c in enumerated
                    if (c.base_a.suite, c.base_a.instruction) == a
                    and (c.base_b.suite, c.base_b.instruction) == b
                    and equivalent(c.instruction, row["instruction"])
                ),
                None,
            )
            out.append(
                ReferenceMatch(
                    ood_suite=row["suite"],
                    instruction=normalize(row["instruction"]),
                    base_a=f"{a[0]}: {a[1]}",
                    base_b=f"{b[0]}: {b[1]}",
                    repairing=_is_repairing(Path(pairs_csv).parent / row["bddl_file"], a, b),
                    found=found,
                )
            )
    return out


def _is_repairing(ood_bddl: Path, a: tuple[str, str], b: tuple[str, str]) -> bool:
    """The OOD goal is (A's object, B's target)."""
    ood_goal = parse_bddl_file(ood_bddl).goal
    a_goal, b_goal = (parse_bddl_file(load_suite(s).task(i).bddl_path).goal for s, i in (a, b))
    if len(ood_goal) != 1 or len(a_goal) != 1 or len(b_goal) != 1:
        return False
    return ood_goal[0].args == (a_goal[0].args[0], b_goal[0].args[1])


def markdown_table(matches: list[ReferenceMatch]) -> str:
    lines = [
        "| reference OOD task | base A | base B | kind | found as | composition id |",
        "|---|---|---|---|---|---|",
    ]
    for m in matches:
        kind = "re-pairing" if m.repairing else "new object (declared table)"
        found = f"`{m.found.instruction}`" if m.found else ("**missing**" if m.repairing else "—")
        cid = f"`{m.found.composition_id}`" if m.found else ""
        lines.append(f"| {m.ood_suite}: {m.instruction} | {m.base_a} | {m.base_b} | {kind} | {found} | {cid} |")
    return "\n".join(lines)


def main(argv: list[str]) -> int:
    from actvla.compose.run import compose

    if not argv:
        print(__doc__.strip().splitlines()[-1].strip(), file=sys.stderr)
        return 2
    pairs = Path(argv[1]) if len(argv) > 1 else DEFAULT_PAIRS
    report = compose(Path(argv[0]), ["libero_goal", "libero_spatial"])
    matches = match_reference(list(report.compositions), pairs)
    repairings = [m for m in matches if m.repairing]
    found = [m for m in repairings if m.found]
    matched_ids = {m.found.composition_id for m in found}
    others = [c for c in report.valid() if c.composition_id not in matched_ids]
    found_tasks = {(m.found.ood_suite, m.found.instruction) for m in found}
    other_tasks = {(c.ood_suite, c.instruction) for c in others} - found_tasks
    print(markdown_table(matches))
    print()
    print(f"re-pairings found: {len(found)}/{len(repairings)}")
    print(f"other valid compositions: {len(others)} base pairs, {len(other_tasks)} further distinct tasks")
    print(report.summary())
    return 0 if len(found) == len(repairings) else 1


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
