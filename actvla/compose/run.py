"""The compose stage: base suites (+ a declared table) → BDDL files + `compositions` rows.

Valid BDDLs go to `<workspace>/compositions/<ood-suite>/` (each directory loads as a suite
with `load_suite(dir)`); invalid ones to `<workspace>/compositions/_rejected/<ood-suite>/`
so the reason can be inspected. One composition per (OOD suite, instruction): a declared row
takes precedence over an enumerated pair that composes the same instruction, in the same scene
or another (two compositions of one task would synthesize it twice).
"""
from __future__ import annotations

import hashlib
import logging
import re
from collections import Counter
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Sequence

from tqdm import tqdm

from actvla.benchmarks import PAIRS_CSV
from actvla.compose.base_tasks import load_base_tasks
from actvla.compose.bddl import render_bddl, sha256_text
from actvla.compose.declared import DeclaredRow, read_declared_table
from actvla.compose.grammar import meaning
from actvla.compose.pairing import Candidate, enumerate_candidates
from actvla.compose.validate import VALIDATOR, validate_bddl
from actvla.files import write_atomic
from actvla.manifest import open_manifest
from actvla.manifest.compositions import cached_validation, record_validation, upsert_compositions
from actvla.workspace import compositions_dir
from schemas.compose import (
    BaseTask,
    ComposeReport,
    Composition,
    CompositionSource,
    CompositionVerdict,
    ExcludedTask,
    TaskRef,
)

log = logging.getLogger(__name__)
REJECTED_DIR = "_rejected"
STAGING_DIR = "_staging"
REFERENCE = "reference"  # from_table: the reference OOD tasks' declared pairs (actvla/benchmarks/libero_ood)


@dataclass(frozen=True)
class _Draft:
    source: CompositionSource
    ood_suite: str
    base_a: TaskRef
    base_b: TaskRef
    instruction: str | None
    file_name: str
    text: str | None
    rejection: str | None
    lambda_policy_queries: int | None = None
    superseded: bool = False
    scenes: tuple[str, ...] = ()

    @property
    def composition_id(self) -> str:
        """One id per pair of base scenes: the base instructions name them, and where a suite
        repeats an instruction (libero_90) the BDDL names of both scenes join the key (`scenes`),
        so pairs in other scenes never share an id and overwrite each other's row."""
        key = "|".join(
            [self.source.value, self.ood_suite, self.base_a.suite, self.base_a.instruction]
            + [self.base_b.suite, self.base_b.instruction, self.instruction or "", self.file_name, *self.scenes]
        )
        return "cmp-" + hashlib.sha256(key.encode()).hexdigest()[:16]


def compose(workspace: Path, suites: Sequence[str], from_table: Path | str | None = None, *,
            progress: bool = True) -> ComposeReport:
    """Enumerate compositions of `suites`, register the declared ones of `from_table` ('reference': the
    packaged reference OOD tasks' pairs.csv), write and validate their BDDL files and upsert every
    composition (valid or not) into the manifest; `progress`: a bar over the drafts (validating one in an
    env takes about a second)."""
    if not suites and from_table is None:
        raise ValueError("nothing to compose: pass at least one --suite or a --from-table FILE")
    if str(from_table) == REFERENCE:
        from_table = PAIRS_CSV
    workspace = Path(workspace)
    tasks = [t for suite in dict.fromkeys(suites) for t in load_base_tasks(suite)]
    drafts = [_declared_draft(r) for r in read_declared_table(from_table)] if from_table else []
    repeated = _repeated_instructions(tasks)
    drafts += [_enumerated_draft(c, repeated) for c in enumerate_candidates(tasks)]
    drafts = _one_task_per_instruction(drafts)
    with open_manifest(workspace) as manifest:
        verdicts, validated = {}, 0
        claimed = {(d.ood_suite, d.file_name) for d in drafts if d.text is not None}
        for d in tqdm(drafts, desc="validate compositions", unit="draft", disable=not progress):
            if d.superseded and (d.ood_suite, d.file_name) not in claimed:
                _valid_path(workspace, d).unlink(missing_ok=True)  # an earlier run's file for this task
            if d.text is None or (d.ood_suite, d.file_name) in verdicts:
                continue
            verdict, fresh = _verdict(manifest, workspace, d)
            verdicts[(d.ood_suite, d.file_name)] = verdict
            validated += fresh
        _remove_if_empty(compositions_dir(workspace, STAGING_DIR))
        compositions = [_record(workspace, d, verdicts.get((d.ood_suite, d.file_name))) for d in drafts]
        upsert_compositions(manifest, compositions)
    report = ComposeReport(
        workspace=workspace,
        suites=tuple(dict.fromkeys(suites)),
        from_table=from_table,
        compositions=tuple(compositions),
        excluded_tasks=tuple(
            ExcludedTask(suite=t.suite, name=t.name, instruction=t.instruction, reason=t.exclusion) for t in tasks if not t.eligible
        ),
        validated=validated,
    )
    log.info("compose: %s", report.summary())
    return report


def slug(instruction: str) -> str:
    return re.sub(r"[^a-z0-9]+", "_", instruction.lower()).strip("_")


def _repeated_instructions(tasks: list[BaseTask]) -> set[tuple[str, str]]:
    """(suite, instruction) that several scenes of the suite carry: their instruction alone does not name a scene."""
    counts = Counter((t.suite, t.instruction) for t in tasks)
    return {key for key, n in counts.items() if n > 1}


def _enumerated_draft(c: Candidate, repeated: set[tuple[str, str]]) -> _Draft:
    named_by_file = {(c.a.suite, c.a.instruction), (c.b.suite, c.b.instruction)} & repeated
    return _Draft(
        source=CompositionSource.ENUMERATED,
        ood_suite=c.ood_suite,
        base_a=c.a.ref,
        base_b=c.b.ref,
        instruction=c.instruction,
        file_name=slug(c.instruction) + ".bddl",
        text=render_bddl(c.scene) if c.scene is not None else None,
        rejection=c.rejection,
        scenes=(c.a.name, c.b.name) if named_by_file else (),
    )


def _declared_draft(r: DeclaredRow) -> _Draft:
    return _Draft(
        source=CompositionSource.DECLARED,
        ood_suite=r.ood_suite,
        base_a=r.base_a,
        base_b=r.base_b,
        instruction=r.instruction,
        file_name=r.bddl_file.name,
        text=r.text,
        rejection=r.rejection,
        lambda_policy_queries=r.lambda_policy_queries,
    )


def _one_task_per_instruction(drafts: list[_Draft]) -> list[_Draft]:
    """First come (declared rows come first) claims an (OOD suite, instruction meaning) and its file name."""
    by_instruction: dict[tuple, _Draft] = {}
    by_file: dict[tuple[str, str], _Draft] = {}
    out = []
    for d in drafts:
        if d.text is not None:
            key = (d.ood_suite, meaning(d.instruction))
            owner = by_instruction.get(key) or by_file.get((d.ood_suite, d.file_name))
            if owner is not None:
                same = (owner.text, owner.file_name) == (d.text, d.file_name)
                d = replace(
                    d,
                    text=None,
                    superseded=True,
                    rejection=f"superseded: {owner.source.value} composition {owner.composition_id} already defines "
                    f"{owner.instruction!r} in {d.ood_suite} ({owner.file_name}) with "
                    + ("the same scene" if same else "another scene"),
                )
            else:
                by_instruction[key] = by_file[(d.ood_suite, d.file_name)] = d
        out.append(d)
    return out


def _verdict(manifest, workspace: Path, d: _Draft) -> tuple[tuple[bool, str], int]:
    """(valid, reason) of the draft's BDDL, from the cache or a fresh env; places the file by verdict."""
    sha = sha256_text(d.text)
    cached = cached_validation(manifest, sha, VALIDATOR)
    fresh = 0
    if cached is None:
        staged = compositions_dir(workspace, STAGING_DIR) / f"{sha}.bddl"
        write_atomic(staged, d.text)
        log.info("validating %s/%s", d.ood_suite, d.file_name)
        cached = validate_bddl(staged, suite=d.ood_suite, instruction=d.instruction)
        staged.unlink()
        record_validation(manifest, sha, VALIDATOR, *cached)
        fresh = 1
    keep, drop = _valid_path(workspace, d), _rejected_path(workspace, d)
    if not cached[0]:
        keep, drop = drop, keep
    write_atomic(keep, d.text)
    drop.unlink(missing_ok=True)
    return cached, fresh


def _record(workspace: Path, d: _Draft, verdict: tuple[bool, str] | None) -> Composition:
    valid = d.text is not None and verdict[0]
    if d.text is None:
        path, sha, reason = None, None, d.rejection
    else:
        path = _valid_path(workspace, d) if valid else _rejected_path(workspace, d)
        sha, reason = sha256_text(d.text), verdict[1]
    return Composition(
        composition_id=d.composition_id,
        ood_suite=d.ood_suite,
        base_a=d.base_a,
        base_b=d.base_b,
        instruction=d.instruction,
        bddl_path=path,
        bddl_sha256=sha,
        verdict=CompositionVerdict.VALID if valid else CompositionVerdict.INVALID,
        reason=reason,
        lambda_policy_queries=d.lambda_policy_queries,
        source=d.source,
    )


def _valid_path(workspace: Path, d: _Draft) -> Path:
    return compositions_dir(workspace, d.ood_suite) / d.file_name


def _rejected_path(workspace: Path, d: _Draft) -> Path:
    return compositions_dir(workspace, REJECTED_DIR) / d.ood_suite / d.file_name


def _remove_if_empty(directory: Path) -> None:
    if directory.is_dir() and not any(directory.iterdir()):
        directory.rmdir()
