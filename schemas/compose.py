"""Compose stage: parsed base tasks, instruction parts and the composition records it hands on."""
from __future__ import annotations

from enum import StrEnum
from pathlib import Path

from pydantic import BaseModel, ConfigDict, Field


class Predicate(BaseModel):
    """One BDDL atom, e.g. (On akita_black_bowl_1 plate_1); `name` keeps the file's spelling."""

    model_config = ConfigDict(frozen=True)

    name: str
    args: tuple[str, ...]

    @property
    def key(self) -> str:
        return self.name.lower()


class Region(BaseModel):
    """A BDDL region: a rectangle on a fixture (ranges) or a named site of a fixture/object (no ranges)."""

    model_config = ConfigDict(frozen=True)

    name: str
    target: str
    ranges: tuple[tuple[float, float, float, float], ...] = ()
    yaw_rotation: tuple[tuple[float, float], ...] = ()

    @property
    def full_name(self) -> str:
        """How predicates refer to it: `<target>_<name>` (LIBERO's convention)."""
        return f"{self.target}_{self.name}"


class SceneSpec(BaseModel):
    """Everything a LIBERO BDDL problem file says, in order, so it can be written back."""

    model_config = ConfigDict(frozen=True)

    problem: str = Field(description="problem class, e.g. LIBERO_Tabletop_Manipulation (the scene family)")
    language: str
    regions: tuple[Region, ...]
    fixtures: tuple[tuple[str, str], ...] = Field(description="(instance, category) pairs")
    objects: tuple[tuple[str, str], ...] = Field(description="(instance, category) pairs")
    obj_of_interest: tuple[str, ...]
    init: tuple[Predicate, ...]
    goal: tuple[Predicate, ...]

    def category(self, instance: str) -> str | None:
        for name, cat in (*self.fixtures, *self.objects):
            if name == instance:
                return cat
        return None

    def region(self, full_name: str) -> Region | None:
        return next((r for r in self.regions if r.full_name == full_name), None)

    def is_fixture(self, instance: str) -> bool:
        return any(name == instance for name, _ in self.fixtures)


class InstructionParts(BaseModel):
    """A single pick-and-place instruction split into the parts compositions recombine."""

    model_config = ConfigDict(frozen=True)

    text: str
    verb: str = Field(description="'put' or 'pick up … and place it'")
    object_noun: str = Field(description="e.g. 'black bowl'")
    location_phrase: str | None = Field(default=None, description="e.g. 'from table center'")
    relation_phrase: str = Field(description="'on', 'in', 'on top of', …")
    target_phrase: str = Field(description="e.g. 'the plate'")

    @property
    def object_phrase(self) -> str:
        return " ".join(["the", self.object_noun, *([self.location_phrase] if self.location_phrase else [])])


class TargetKind(StrEnum):
    OBJECT = "object"  # a movable object (plate, bowl)
    FIXTURE_REGION = "fixture_region"  # a site of a fixture (stove cook region, cabinet top)
    TABLE_REGION = "table_region"  # a rectangle on the table
    OBJECT_REGION = "object_region"  # a site of a movable object (a caddy compartment)


class GoalSpec(BaseModel):
    """The goal of a single pick-and-place: relation(object, target)."""

    model_config = ConfigDict(frozen=True)

    relation: str = Field(description="BDDL predicate as spelled, 'On' or 'In'")
    object: str
    object_category: str
    target: str = Field(description="object instance or region full name")
    target_kind: TargetKind
    target_category: str = Field(description="category of the target object or of the fixture carrying the region")
    target_owner: str = Field(description="the instance that carries the target (itself for an object)")


class TaskRef(BaseModel):
    model_config = ConfigDict(frozen=True)

    suite: str
    instruction: str


class BaseTask(BaseModel):
    """A base task read into parts; `exclusion` says why it cannot enter a composition."""

    model_config = ConfigDict(frozen=True)

    suite: str
    name: str
    instruction: str
    bddl_path: Path
    scene: SceneSpec
    parts: InstructionParts | None = None
    goal: GoalSpec | None = None
    exclusion: str | None = None

    @property
    def ref(self) -> TaskRef:
        return TaskRef(suite=self.suite, instruction=self.instruction)

    @property
    def eligible(self) -> bool:
        return self.exclusion is None


class CompositionVerdict(StrEnum):
    VALID = "valid"
    INVALID = "invalid"


class CompositionSource(StrEnum):
    ENUMERATED = "enumerated"
    DECLARED = "declared"


class Composition(BaseModel):
    """One manifest row: a base pair (A's object → B's target), its composed task and verdict."""

    composition_id: str
    ood_suite: str
    base_a: TaskRef
    base_b: TaskRef
    instruction: str | None = Field(default=None, description="None when the pair was rejected before composing")
    bddl_path: Path | None = None
    bddl_sha256: str | None = None
    verdict: CompositionVerdict
    reason: str = ""
    lambda_policy_queries: int | None = None
    source: CompositionSource


class ExcludedTask(BaseModel):
    suite: str
    name: str = Field(default="", description="BDDL file stem (instructions repeat in libero_90)")
    instruction: str
    reason: str


class ComposeReport(BaseModel):
    """What a compose run did: every composition (valid or not) and the base tasks kept out."""

    workspace: Path
    suites: tuple[str, ...]
    from_table: Path | None = None
    compositions: tuple[Composition, ...]
    excluded_tasks: tuple[ExcludedTask, ...]
    validated: int = Field(description="BDDL files validated in an env this run (others came from the cache)")

    def valid(self) -> list[Composition]:
        return [c for c in self.compositions if c.verdict == CompositionVerdict.VALID]

    def summary(self) -> str:
        n_valid = len(self.valid())
        tasks = {(c.ood_suite, c.instruction) for c in self.valid()}
        return (
            f"{len(self.compositions)} compositions: {n_valid} valid ({len(tasks)} distinct tasks), "
            f"{len(self.compositions) - n_valid} invalid; {len(self.excluded_tasks)} base tasks excluded; "
            f"{self.validated} BDDL files validated in an env"
        )

    def as_text(self) -> str:
        """The summary, then each excluded base task with its reason (a count alone hides a broken file)."""
        lines = [self.summary()]
        lines += [f"  excluded {t.suite} {t.name} ({t.instruction!r}): {t.reason}" for t in self.excluded_tasks]
        return "\n".join(lines)
