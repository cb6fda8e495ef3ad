"""Resolve the compositions of OOD suites for synthesis, refusing bad input before any rollout.

A composition's base tasks A/B, its declared λ and its id come from the `compositions`
table (the compose stage's output, the source evaluation's steering resolver reads first);
T_A and T_B from the `latents` table of the checkpoint. Refused up front: an OOD suite
without valid compositions, a base task without accepted original demonstrations, a base
task without latents (or with latents of another shape; only strategies that steer text latents read
them), a declared λ ≤ 0, a recording config whose camera features differ from the originals', and
(relabel with a grasp map) a base task whose originals never close the gripper.
"""
from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Sequence

from actvla.latents import latents_for, select_compositions
from actvla.manifest.compositions import read_compositions
from actvla.manifest.db import Manifest, open_manifest
from actvla.manifest.episodes import ORIGINAL_ORIGINS, default_base_suite
from actvla.recording.features import dataset_features
from actvla.sim.suites import load_suite
from actvla.synthesis.grasp_map import base_grasps
from actvla.synthesis.relabel import relabel_names
from actvla.workspace import compositions_dir, dataset_root
from schemas.compose import Composition
from schemas.recording import RecordingConfig
from schemas.synthesis import CompositionPlan, RelabelNames, SynthesisConfig

_ORIGINALS = [o.value for o in ORIGINAL_ORIGINS]


def plan_compositions(
    workspace: Path, checkpoint_sha256: str, ood_suites: Sequence[str], cfg: SynthesisConfig,
    policy_shape: tuple[int, int, int] | None, tasks: Sequence[str] | None = None,
) -> list[CompositionPlan]:
    """One plan per valid composition of each OOD suite (of those named in `tasks`, composed instructions,
    when given); `policy_shape` = (n_layers, text_len, d) to check T against."""
    if not ood_suites:
        raise ValueError("no OOD suites to synthesize: name at least one composed suite (e.g. libero_goal_ood)")
    drafts = []
    with open_manifest(workspace) as m:
        by_suite = {}
        for suite in dict.fromkeys(ood_suites):
            if not compositions_dir(workspace, suite).is_dir():
                raise ValueError(
                    f"no composed suite {suite!r} at {compositions_dir(workspace, suite)}: run `actvla compose` first"
                )
            by_suite[suite] = [c for c in read_compositions(m, ood_suite=suite, valid_only=True) if c.instruction]
            if not by_suite[suite]:
                raise ValueError(f"the manifest has no valid compositions of {suite!r}: run `actvla compose` for it first")
        if tasks is not None:
            chosen = {c.composition_id for c in select_compositions([c for cs in by_suite.values() for c in cs], tasks)}
            by_suite = {s: [c for c in cs if c.composition_id in chosen] for s, cs in by_suite.items()}
        for suite, comps in by_suite.items():
            if not comps:
                continue
            target = cfg.target_per_composition or originals_per_task(m, suite)
            for c in comps:
                if c.lambda_policy_queries is not None and c.lambda_policy_queries <= 0:
                    raise ValueError(
                        f"composition {c.instruction!r} ({c.composition_id}) declares λ = {c.lambda_policy_queries}; "
                        "λ counts policy queries and must be > 0: fix its compositions table row, or set the strategy's λ (strategy.lam=...)"
                    )
                for base in (c.base_a, c.base_b):
                    check_same_recording(workspace, base.suite, cfg.recording)
                    if _originals(m, base.suite, base.instruction) == 0:
                        raise ValueError(
                            f"composition {c.instruction!r} needs original demonstrations of its base task "
                            f"{base.instruction!r} ({base.suite}), and the manifest has none accepted: run "
                            f"`actvla originals --suite {base.suite} --task '{base.instruction}'` first"
                        )
                drafts.append((c, target))
    relabels = [s for s in cfg.strategies if s.name == "relabel"]
    names = {}
    if relabels:
        backdrop = any(s.backdrop for s in relabels)  # B's scene, for the relabels that show it
        grasp = any(s.grasp_map != "off" for s in relabels)  # the base tasks' grasps, for those that map them
        names = {c.composition_id: _relabel_names(workspace, c, backdrop, grasp) for c, _ in drafts}
    if not cfg.uses_latents:
        return [_plan(c, target, None, names.get(c.composition_id)) for c, target in drafts]
    bases = [x for c, _ in drafts for x in (c.base_a.instruction, c.base_b.instruction)]
    latents = latents_for(workspace, checkpoint_sha256, bases)
    if policy_shape is not None:
        for instruction, (record, _) in latents.items():
            shape = (record.n_layers, record.text_len, record.d_model)
            if shape != policy_shape:
                raise ValueError(
                    f"latents {record.latent_id} of {instruction!r} have shape {shape}, the policy needs {policy_shape}"
                )
    return [_plan(c, target, latents, names.get(c.composition_id)) for c, target in drafts]


def _relabel_names(workspace: Path, c: Composition, backdrop: bool, grasp: bool) -> RelabelNames:
    """Strategy relabel: the objects the composed task and its base tasks move, from their BDDL files (and
    B's scene, with `backdrop`; the base tasks' grasps, with `grasp`)."""
    composed = load_suite(str(compositions_dir(workspace, c.ood_suite).resolve())).task(c.instruction).bddl_path
    names = relabel_names(composed, c.base_a, c.base_b, backdrop)
    return names.model_copy(update={"grasp": base_grasps(workspace, c.base_a, c.base_b)}) if grasp else names


def _plan(c: Composition, target: int, latents: dict | None, relabel: RelabelNames | None = None) -> CompositionPlan:
    """The plan of composition `c`; `latents`: {base instruction: (LatentRecord, tensor)}, None when no strategy reads them."""
    steering = {} if latents is None else dict(
        latent_a=latents[c.base_a.instruction][0].latent_id, latent_b=latents[c.base_b.instruction][0].latent_id,
        latent_a_path=latents[c.base_a.instruction][0].path, latent_b_path=latents[c.base_b.instruction][0].path,
    )
    return CompositionPlan(
        composition_id=c.composition_id, ood_suite=c.ood_suite, instruction=c.instruction,
        base_a_suite=c.base_a.suite, base_a=c.base_a.instruction, base_b_suite=c.base_b.suite,
        base_b=c.base_b.instruction, declared_lam=c.lambda_policy_queries, target=target, relabel=relabel, **steering,
    )


def check_same_recording(workspace: Path, suite: str, recording: RecordingConfig) -> None:
    """Synthetic episodes must have the originals' camera features: the same cameras, size and storage (the
    names may differ: a LeRobot checkpoint's synthetic episodes carry its training data's names)."""
    for origin in _ORIGINALS:
        info = dataset_root(workspace, suite, origin) / "meta" / "info.json"
        if not info.exists():
            continue
        have = _images(json.loads(info.read_text())["features"])
        want = _images(dataset_features((), recording))
        if sorted(_cameras(have).values()) != sorted(_cameras(want).values()):
            raise ValueError(
                f"the originals at {info.parent.parent} have camera features {sorted(have) or 'none'} "
                f"({_describe(have)}) but this synthesis would record {sorted(want) or 'none'} ({_describe(want)}): "
                f"record as they were: {_fix(have)}"
            )


def _images(features: dict) -> dict:
    return {k: v for k, v in features.items() if v["dtype"] in ("video", "image")}


def _cameras(features: dict) -> dict:
    return {k: (v["dtype"], list(v["shape"])) for k, v in features.items()}


def _fix(originals: dict) -> str:
    """How to record like `originals` (their camera features), on the command line and in Python."""
    sizes = sorted({v["shape"][0] for v in originals.values()})
    if not sizes:
        return "`actvla synthesize --no-cameras` (SynthesisConfig(recording=STATE_ONLY))"
    return (f"`actvla synthesize --image-size {sizes[0]}` (SynthesisConfig(recording=RecordingConfig("
            f"image_size={sizes[0]})))" if len(sizes) == 1 else "SynthesisConfig(recording=...) with their cameras")


def _describe(features: dict) -> str:
    return ", ".join(f"{v['dtype']} {tuple(v['shape'])}" for v in features.values()) or "state only"


def base_suite_of(m: Manifest, ood_suite: str) -> str | None:
    """The original suite an OOD suite's volume is measured against (suites.base_suite, else by name)."""
    row = m.fetchone("SELECT base_suite FROM suites WHERE name = ?", [ood_suite])
    return (row[0] if row and row[0] else None) or default_base_suite(ood_suite)


def originals_per_task(m: Manifest, ood_suite: str) -> int:
    """Accepted originals per task of the OOD suite's base suite (rounded up): the parity target."""
    base = base_suite_of(m, ood_suite)
    if base is None:
        raise ValueError(
            f"cannot tell which original suite {ood_suite!r} is measured against (name it <suite>_ood or "
            "register its base_suite); or pass target_per_composition"
        )
    accepted, tasks = m.fetchone(
        "SELECT count(*), count(DISTINCT task) FROM episodes WHERE suite = ? AND verdict = 'accepted' "
        "AND list_contains(?, origin)",
        [base, _ORIGINALS],
    )
    if not accepted:
        raise ValueError(
            f"the base suite {base!r} of {ood_suite!r} has no accepted original episodes, so parity has no target: "
            f"record originals first (`actvla originals --suite {base}`) or pass target_per_composition"
        )
    return math.ceil(accepted / tasks)


def _originals(m: Manifest, suite: str, instruction: str) -> int:
    return int(m.fetchone(
        "SELECT count(*) FROM episodes WHERE suite = ? AND task = ? AND verdict = 'accepted' AND list_contains(?, origin)",
        [suite, instruction, _ORIGINALS],
    )[0])
