"""Read LIBERO BDDL problem files into a SceneSpec and write a SceneSpec back as BDDL text.

LIBERO's own parser returns loose dicts and fails with bare KeyErrors; compositions need a
structured, editable scene and exact text output, so this module owns both directions.
"""
from __future__ import annotations

import difflib
import hashlib
import re
from functools import lru_cache
from pathlib import Path

from schemas.compose import Predicate, Region, SceneSpec

_TOKEN = re.compile(r"\(|\)|[^\s()]+")
_SECTIONS = ("domain", "language", "regions", "fixtures", "objects", "obj_of_interest", "init", "goal")
# The table (or floor) each LIBERO problem class builds itself: its `_load_fixtures_in_arena`
# skips these fixture types, so they are not in the object registry.
ARENA_FIXTURES = ("table", "kitchen_table", "living_room_table", "study_table", "coffee_table", "floor")


class BddlParseError(ValueError):
    """A BDDL file that is not a LIBERO problem file; the message names the file and the defect."""


def sha256_text(text: str) -> str:
    return hashlib.sha256(text.encode()).hexdigest()


def parse_bddl_file(path: Path) -> SceneSpec:
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"BDDL file not found: {path}")
    return parse_bddl(path.read_text(), source=str(path))


def parse_bddl(text: str, *, source: str = "<text>") -> SceneSpec:
    """The scene of a LIBERO problem file whose problem class and types LIBERO knows."""
    try:
        scene = _scene_from_tree(_read_sexpr(text))
    except BddlParseError as exc:
        raise BddlParseError(f"{source}: {exc} (expected a LIBERO problem file: (define (problem …) …))") from None
    unknown = unknown_libero_type(scene)
    if unknown:
        raise BddlParseError(f"{source}: {unknown}")
    return scene


def unknown_libero_type(scene: SceneSpec) -> str | None:
    """What LIBERO's registries lack (problem class, object or fixture type), or None.

    Checked at parse time because LIBERO's env build fails on them much later, with a bare KeyError.
    """
    problems, types = _libero_registries()
    if scene.problem.lower() not in problems:
        return f"unknown problem class {scene.problem!r}{_did_you_mean(scene.problem.lower(), problems)}"
    for kind, pairs, arena in (("object", scene.objects, ()), ("fixture", scene.fixtures, ARENA_FIXTURES)):
        for name, category in pairs:
            if category.lower() not in types and category.lower() not in arena:
                return (f"{kind} {name} has type {category!r}, which LIBERO's object registry does not know"
                        f"{_did_you_mean(category.lower(), types)}")
    return None


def _did_you_mean(word: str, known) -> str:
    close = difflib.get_close_matches(word, list(known), n=3)
    return f"; use one LIBERO registers, e.g. {', '.join(close)}" if close else "; use one LIBERO registers"


@lru_cache(maxsize=1)
def _libero_registries() -> tuple[frozenset[str], frozenset[str]]:
    """(problem classes, object and fixture types) LIBERO registers, lower case as it looks them up."""
    from actvla.sim import headless  # noqa: F401  (sets MUJOCO_GL before libero imports robosuite)
    from libero.libero.envs.bddl_base_domain import TASK_MAPPING
    from libero.libero.envs.objects import get_object_dict

    return frozenset(TASK_MAPPING), frozenset(get_object_dict())


def _read_sexpr(text: str) -> list:
    text = re.sub(r";[^\n]*", "", text)  # BDDL comments
    stack: list[list] = [[]]
    for tok in _TOKEN.findall(text):
        if tok == "(":
            stack.append([])
        elif tok == ")":
            if len(stack) == 1:
                raise BddlParseError("unbalanced ')'")
            done = stack.pop()
            stack[-1].append(done)
        else:
            stack[-1].append(tok)
    if len(stack) != 1:
        raise BddlParseError(f"{len(stack) - 1} unclosed '('")
    top = stack[0]
    if len(top) != 1 or not isinstance(top[0], list) or not top[0] or top[0][0] != "define":
        raise BddlParseError("the file must hold exactly one (define …) form")
    return top[0]


def _scene_from_tree(tree: list) -> SceneSpec:
    problem = None
    sections: dict[str, list] = {}
    for item in tree[1:]:
        if not isinstance(item, list) or not item:
            raise BddlParseError(f"unexpected atom {item!r} inside (define …)")
        head = item[0]
        if head == "problem" and len(item) == 2:
            problem = item[1]
        elif isinstance(head, str) and head.startswith(":") and head[1:] in _SECTIONS:
            sections[head[1:]] = item[1:]
        else:
            raise BddlParseError(f"unknown section {head!r}")
    missing = [s for s in ("language", "regions", "fixtures", "objects", "init", "goal") if s not in sections]
    if problem is None or missing:
        raise BddlParseError(f"missing {', '.join((['(problem …)'] if problem is None else []) + missing)}")
    return SceneSpec(
        problem=problem,
        language=" ".join(_atoms(sections["language"], "language")),
        regions=tuple(_region(r) for r in sections["regions"]),
        fixtures=_typed_list(sections["fixtures"], "fixtures"),
        objects=_typed_list(sections["objects"], "objects"),
        obj_of_interest=tuple(_atoms(sections.get("obj_of_interest", []), "obj_of_interest")),
        init=tuple(_predicate(p) for p in sections["init"]),
        goal=_goal(sections["goal"]),
    )


def _atoms(items: list, where: str) -> list[str]:
    if any(isinstance(i, list) for i in items):
        raise BddlParseError(f"(:{where} …) must hold only words")
    return items


def _typed_list(items: list, where: str) -> tuple[tuple[str, str], ...]:
    """`a b - type c - type2` → ((a, type), (b, type), (c, type2))."""
    words = _atoms(items, where)
    out, pending, i = [], [], 0
    while i < len(words):
        if words[i] == "-":
            if i + 1 >= len(words) or not pending:
                raise BddlParseError(f"(:{where} …): '-' must sit between instance names and a type")
            out.extend((name, words[i + 1]) for name in pending)
            pending, i = [], i + 2
        else:
            pending.append(words[i])
            i += 1
    if pending:
        raise BddlParseError(f"(:{where} …): {' '.join(pending)} have no '- type'")
    return tuple(out)


def _region(item) -> Region:
    if not isinstance(item, list) or len(item) < 2 or not isinstance(item[0], str):
        raise BddlParseError(f"malformed region {item!r}")
    fields: dict[str, list] = {}
    for part in item[1:]:
        if not isinstance(part, list) or not part or not str(part[0]).startswith(":"):
            raise BddlParseError(f"region {item[0]}: malformed field {part!r}")
        fields[part[0][1:]] = part[1:]
    if "target" not in fields or len(fields["target"]) != 1:
        raise BddlParseError(f"region {item[0]} has no (:target …)")
    return Region(
        name=item[0],
        target=fields["target"][0],
        ranges=tuple(_numbers(r, 4, item[0]) for r in _one_list(fields.get("ranges"), item[0])),
        yaw_rotation=tuple(_numbers(r, 2, item[0]) for r in _one_list(fields.get("yaw_rotation"), item[0])),
    )


def _one_list(field: list | None, region: str) -> list:
    if field is None:
        return []
    if len(field) != 1 or not isinstance(field[0], list):
        raise BddlParseError(f"region {region}: ranges must be written ((…) (…))")
    return field[0]


def _numbers(item, n: int, region: str) -> tuple:
    try:
        values = tuple(float(v) for v in item)
    except (TypeError, ValueError):
        raise BddlParseError(f"region {region}: {item!r} is not a tuple of numbers") from None
    if len(values) != n:
        raise BddlParseError(f"region {region}: expected {n} numbers, got {len(values)}")
    return values


def _predicate(item) -> Predicate:
    if not isinstance(item, list) or not item or any(isinstance(a, list) for a in item):
        raise BddlParseError(f"malformed predicate {item!r}")
    return Predicate(name=item[0], args=tuple(item[1:]))


def _goal(items: list) -> tuple[Predicate, ...]:
    if len(items) != 1 or not isinstance(items[0], list) or not items[0]:
        raise BddlParseError("(:goal …) must hold one formula")
    formula = items[0]
    if str(formula[0]).lower() == "and":
        return tuple(_predicate(p) for p in formula[1:])
    return (_predicate(formula),)


# -- writing ---------------------------------------------------------------------------
def render_bddl(scene: SceneSpec) -> str:
    """BDDL text in LIBERO's layout; parse_bddl(render_bddl(s)) == s."""
    out = [
        f"(define (problem {scene.problem})",
        "  (:domain robosuite)",
        f"  (:language {scene.language})",
        "    (:regions",
    ]
    for r in scene.regions:
        out += [f"      ({r.name}", f"          (:target {r.target})"]
        if r.ranges:
            out += _tuple_block("ranges", r.ranges)
        if r.yaw_rotation:
            out += _tuple_block("yaw_rotation", r.yaw_rotation)
        out.append("      )")
    out += ["    )", "", "  (:fixtures"] + _typed_lines(scene.fixtures) + ["  )", "", "  (:objects"]
    out += _typed_lines(scene.objects) + ["  )", "", "  (:obj_of_interest"]
    out += [f"    {o}" for o in scene.obj_of_interest] + ["  )", "", "  (:init"]
    out += [f"    {_pred(p)}" for p in scene.init] + ["  )", "", "  (:goal"]
    out += [f"    (And {' '.join(_pred(p) for p in scene.goal)})", "  )", "", ")", ""]
    return "\n".join(out)


def _tuple_block(field: str, rows: tuple[tuple[float, ...], ...]) -> list[str]:
    body = [f"              ({' '.join(repr(v) for v in row)})" for row in rows]
    return [f"          (:{field} ("] + body + ["            )", "          )"]


def _typed_lines(pairs: tuple[tuple[str, str], ...]) -> list[str]:
    """Group consecutive instances of one type on one line, as LIBERO writes them."""
    lines: list[tuple[list[str], str]] = []
    for name, cat in pairs:
        if lines and lines[-1][1] == cat:
            lines[-1][0].append(name)
        else:
            lines.append(([name], cat))
    return [f"    {' '.join(names)} - {cat}" for names, cat in lines]


def _pred(p: Predicate) -> str:
    return f"({' '.join((p.name, *p.args))})"
