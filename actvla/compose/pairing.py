"""Enumerate base pairs (A, B): A's object goes to B's target, in A's scene.

Pairs are formed within a suite and across suites of the same scene family (the BDDL
problem class). A pair that cannot be a new task keeps its reason: already a base task,
physically absurd, a scene that cannot hold it, or a duplicate — another pair builds the same
scene in the same OOD suite ("put the cream cheese on the plate" from the bowl-on-plate task of
libero_goal and from each of libero_spatial's ten). A duplicate would be synthesized twice, and
rolled out plain from the same starts it records the same episodes twice, so one pair per scene
is kept: the one closest to A — B from A's suite, then B moving A's kind of object (so T_A − T_B
differs mostly in the target), then B moving what A's object goes to (the paper's chains: "in the
bowl" + "the bowl on the plate") — first come among equals.
"""
from __future__ import annotations

from dataclasses import dataclass, replace

from actvla.compose.grammar import compose_instruction
from actvla.compose.scene import CompositionRejected, compose_scene, map_target
from schemas.compose import BaseTask, SceneSpec, TargetKind

# Targets that physically take only some objects: the rack's slot holds a bottle by its neck.
TARGET_ACCEPTS = {"wine_rack": ("wine_bottle",)}


@dataclass(frozen=True)
class Candidate:
    """One enumerated pair; `scene` is set when the pair composed, `rejection` when it did not."""

    a: BaseTask
    b: BaseTask
    ood_suite: str
    instruction: str
    scene: SceneSpec | None
    rejection: str | None


def ood_suite_of(a: BaseTask) -> str:
    """A composition lives in the OOD suite of the base suite that provides its scene (A's)."""
    return f"{a.suite}_ood"


def enumerate_candidates(tasks: list[BaseTask]) -> list[Candidate]:
    eligible = [t for t in tasks if t.eligible]
    nouns = object_nouns(eligible)
    out = []
    for a in eligible:
        for b in eligible:
            if a is b or a.scene.problem != b.scene.problem:
                continue
            instruction = compose_instruction(
                object_noun(a, nouns), a.parts.location_phrase, b.parts.relation_phrase, b.parts.target_phrase
            )
            try:
                scene, rejection = _compose(a, b, instruction, eligible), None
            except CompositionRejected as exc:
                scene, rejection = None, str(exc)
            out.append(Candidate(a, b, ood_suite_of(a), instruction, scene, rejection))
    return _one_pair_per_scene(out)


def _kinship(c: Candidate) -> tuple[bool, bool, bool]:
    """Sort key, closest first (see the module docstring)."""
    a, b = c.a.goal, c.b.goal
    return c.b.suite != c.a.suite, b.object_category != a.object_category, b.object_category != a.target_category


def _one_pair_per_scene(candidates: list[Candidate]) -> list[Candidate]:
    """Keep one pair per scene, the scene compared without its wording: "… on the plate" and
    "… on the left plate" building one scene are one task."""
    kept: dict[tuple[str, SceneSpec], Candidate] = {}
    for c in sorted((c for c in candidates if c.scene is not None), key=_kinship):
        kept.setdefault(_scene_key(c), c)
    out = []
    for c in candidates:
        owner = kept.get(_scene_key(c)) if c.scene is not None else None
        if owner is not None and owner is not c:
            worded = "" if owner.instruction == c.instruction else f", worded {owner.instruction!r}"
            c = replace(c, scene=None, rejection=(
                f"duplicate: the pair ({owner.a.suite} {owner.a.instruction!r}, {owner.b.suite} "
                f"{owner.b.instruction!r}) builds the same scene in {c.ood_suite}{worded}"
            ))
        out.append(c)
    return out


def _scene_key(c: Candidate) -> tuple[str, SceneSpec]:
    return c.ood_suite, c.scene.model_copy(update=dict(language=""))


def object_noun(a: BaseTask, nouns: dict[str, str]) -> str:
    """The name of A's object in the composed instruction: its kind's shortest name, unless A's
    scene holds several of that kind and only A's own words tell which ("the middle black bowl";
    a location phrase, kept anyway, tells it in libero_spatial)."""
    if a.parts.location_phrase or _instances(a.scene, a.goal.object_category) == 1:
        return nouns[a.goal.object_category]
    return a.parts.object_noun


def _instances(scene: SceneSpec, category: str) -> int:
    return sum(1 for _, c in scene.objects if c == category)


def _ambiguous_target(a: BaseTask, b: BaseTask) -> str | None:
    """Why B's words for its target do not say which object of A's scene is meant, or None.

    B's scene had one of the target's kind, so B said just "the plate"; in A's scene with two
    plates that names neither (a qualified phrase, "the left plate", came from a scene that needed it).
    """
    kind = b.goal.target_category
    if b.goal.target_kind not in (TargetKind.OBJECT, TargetKind.OBJECT_REGION):
        return None
    here, there = _instances(a.scene, kind), _instances(b.scene, kind)
    if here > 1 and there == 1:
        return (f"ambiguous target: A's scene holds {here} objects of type {kind} and B's "
                f"{b.parts.target_phrase!r} says which only in B's scene, where it is the only one")
    return None


def object_nouns(tasks: list[BaseTask]) -> dict[str, str]:
    """Per object category, the shortest name the base instructions give it ('bowl' over 'black bowl')."""
    names: dict[str, set[str]] = {}
    for t in tasks:
        names.setdefault(t.goal.object_category, set()).add(t.parts.object_noun)
    return {cat: min(ns, key=lambda n: (len(n), n)) for cat, ns in names.items()}


def _compose(a: BaseTask, b: BaseTask, instruction: str, eligible: list[BaseTask]) -> SceneSpec:
    target = map_target(a, b)
    obj = a.goal.object
    if target == obj or b.goal.target_owner == obj and b.goal.target_category == a.goal.object_category:
        raise CompositionRejected(f"physically absurd: the target ({target}) is A's object itself")
    accepts = TARGET_ACCEPTS.get(b.goal.target_category)
    if accepts and a.goal.object_category not in accepts:
        raise CompositionRejected(
            f"physically absurd: a {b.goal.target_category} takes only {', '.join(accepts)}, "
            f"not {a.goal.object_category}"
        )
    ambiguous = _ambiguous_target(a, b)
    if ambiguous:
        raise CompositionRejected(ambiguous)
    for t in eligible:
        same_scene = t.suite == a.suite and t.scene.problem == a.scene.problem
        if same_scene and (t.goal.object, t.goal.target) == (obj, target):
            raise CompositionRejected(f"already a base task: {t.suite} {t.instruction!r}")
    return compose_scene(a, b, instruction)
