"""The names objects go by outside the simulator: their category, numbered per scene.

LIBERO names an instance after its category (`akita_black_bowl_1 - akita_black_bowl`), and a
state-reading policy knows an object by that name: it is the only identity it sees. Six of the
20 reference OOD scenes break the convention (their `butter` is called `chocolate_pudding_1`,
a `wine_bottle` is called `cream_cheese_1`), so a name-reading policy would be told a wine
bottle is cream cheese. Datasets, policy inputs and failure reasons therefore call an
instance that is not named after its category `<category>_<k>` and keep every other name (so
every scene of LIBERO's own suites keeps its names); the simulator's instance name is used only
where poses are read.
"""
from __future__ import annotations

import re
from collections import defaultdict
from collections.abc import Mapping

_SUFFIX = re.compile(r"^(.*?)(?:_(\d+))?$")


def _natural(name: str) -> tuple[str, int]:
    stem, number = _SUFFIX.match(name).groups()
    return stem, int(number) if number else 0


def canonical_names(categories: Mapping[str, str]) -> dict[str, str]:
    """{instance: name} for a scene's {instance: category}: an instance named after its category keeps
    its name (`plate_1`, `floor`); any other becomes `<category>_<k>` with the lowest k still free."""
    by_category: dict[str, list[str]] = defaultdict(list)
    for instance, category in categories.items():
        by_category[category].append(instance)
    out = {}
    for category, instances in by_category.items():
        kept = {i for i in instances if _natural(i)[0] == category}
        used = set(kept)
        for instance in sorted(instances, key=_natural):
            if instance in kept:
                out[instance] = instance
                continue
            k = next(k for k in range(1, len(used) + 2) if f"{category}_{k}" not in used)
            out[instance] = f"{category}_{k}"
            used.add(out[instance])
    return out
