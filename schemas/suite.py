"""Suites and tasks: what a stage is asked to work on."""
from __future__ import annotations

from pathlib import Path

from pydantic import BaseModel, ConfigDict, Field


class TaskSpec(BaseModel):
    """One LIBERO task: a BDDL scene + goal, an instruction and (optionally) shipped init states."""

    model_config = ConfigDict(frozen=True)

    suite: str
    name: str = Field(description="file stem of the BDDL file, e.g. put_the_bowl_on_the_plate")
    instruction: str = Field(
        description="lower case; LIBERO's task name for a file named as a LIBERO task, else the file's :language"
    )
    bddl_path: Path
    init_states_path: Path | None = Field(
        default=None, description="LIBERO .pruned_init file; None means sample placements at reset"
    )
    step_budget: int = Field(gt=0, description="policy steps allowed after the settle steps")
    index: int = Field(ge=0, description="position in its suite")


class RejectedFile(BaseModel):
    """A BDDL file of a suite directory that is not a LIBERO task, and why (the reason names the file)."""

    model_config = ConfigDict(frozen=True)

    path: Path
    reason: str


class SuiteSpec(BaseModel):
    """A named list of tasks: a LIBERO benchmark suite or a directory of BDDL files."""

    model_config = ConfigDict(frozen=True)

    name: str
    kind: str = Field(description="'libero' (a registered LIBERO benchmark) or 'bddl_dir'")
    source: str = Field(description="benchmark name or the directory the BDDL files came from")
    step_budget: int = Field(gt=0)
    tasks: tuple[TaskSpec, ...]
    rejected: tuple[RejectedFile, ...] = Field(
        default=(), description="a directory's BDDL files that are not LIBERO tasks; its other files are the tasks"
    )

    def file_verdicts(self) -> list[str]:
        """One line per BDDL file of a directory suite: valid (and its instruction) or the reason it is left out."""
        lines = [f"valid: {t.bddl_path.name} ({t.instruction!r})" for t in self.tasks]
        return lines + [f"left out: {r.reason}" for r in self.rejected]

    def task(self, instruction_or_name: str) -> TaskSpec:
        """The task whose instruction or BDDL stem matches, else a ValueError listing the choices.

        An instruction that several scenes share (libero_90 repeats some) is refused, not
        resolved to the first scene: name the task by its BDDL stem instead.
        """
        key = instruction_or_name.strip().lower()
        named = [t for t in self.tasks if t.name.lower() == key]
        matches = named or [t for t in self.tasks if t.instruction == key]
        if len(matches) == 1:
            return matches[0]
        if matches:
            stems = ", ".join(t.name for t in matches)
            raise ValueError(
                f"instruction {instruction_or_name!r} names {len(matches)} tasks of suite {self.name!r} "
                f"({stems}); give one of these BDDL names instead"
            )
        choices = "\n  ".join(t.instruction for t in self.tasks)
        raise ValueError(
            f"unknown task {instruction_or_name!r} in suite {self.name!r}; choose one of:\n  {choices}"
        )

    def shared_instructions(self) -> dict[str, list[str]]:
        """Instructions that several of the suite's tasks carry, with the BDDL names that carry them."""
        names: dict[str, list[str]] = {}
        for t in self.tasks:
            names.setdefault(t.instruction, []).append(t.name)
        return {i: n for i, n in names.items() if len(n) > 1}
