"""Where original demonstrations start: placements that are not the scenes evaluation scores on.

LIBERO evaluates its suites on their shipped init states, so demonstrations must start elsewhere:
- `sampled`: LIBERO's own placement sampler at the attempt's seed (below the seeds kept for
  evaluation). It reproduces libero_goal's distribution (93.3 % on unseen shipped scenes against
  94–96 % on demonstrated ones, notebook/results.md);
- `perturbed`: a shipped scene with every object shifted together by 1–3 cm in the table plane
  (direction and distance from the seed): the suites whose sampler draws other layouts than the
  shipped ones (libero_spatial: it puts the stove scene's bowl off the stove) keep their layouts,
  and every object stands where no evaluation scene has it;
- `shipped`: the evaluation's own init states (k mod N), kept for experiments that say so; the
  audit then counts each such episode as overlap and `evaluate` refuses to score its checkpoint.
`auto` (the default) takes `perturbed` for the suites in PERTURBED_SUITES and `sampled` elsewhere.
"""
from __future__ import annotations

import numpy as np

from actvla.sim.scene_id import FREE_JOINT, SceneLayout
from schemas.config import Placements

PERTURBED_SUITES = ("libero_spatial",)
SHIFT_M = (0.01, 0.03)


def resolve_placements(placements: Placements, suite: str, has_init_states: bool) -> str:
    """The concrete placements of a recording; a suite without init states can only sample."""
    if not has_init_states:
        if placements in ("shipped", "perturbed"):
            raise ValueError(f"suite {suite!r} ships no init states to start {placements} demonstrations from; "
                             "use --placements sampled (or auto)")
        return "sampled"
    if placements == "auto":
        return "perturbed" if suite in PERTURBED_SUITES else "sampled"
    return placements


def perturbed_state(layout: SceneLayout, state: np.ndarray, seed: int) -> np.ndarray:
    """`state` with every free-jointed object moved by one xy offset of SHIFT_M[0]..SHIFT_M[1] m (from `seed`)."""
    rng = np.random.default_rng([seed, 0x5CE7E])
    angle, distance = rng.uniform(0, 2 * np.pi), rng.uniform(*SHIFT_M)
    offset = distance * np.array([np.cos(angle), np.sin(angle)])
    out = np.array(state, dtype=np.float64, copy=True)
    for _category, joints in layout.bodies:
        for joint_type, i in joints:
            if joint_type == FREE_JOINT:
                out[i:i + 2] += offset
    return out
