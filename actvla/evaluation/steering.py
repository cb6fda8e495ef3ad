"""Resolve a SteeringSpec per evaluated task, and build the controller its strategy (actvla.steering) applies.

Resolution happens once, in the parent process, before any episode runs, so a composed
task without known base tasks (or a latents file missing one of them) fails up front.
"""
from __future__ import annotations

import csv
from pathlib import Path

import torch

from actvla.latents import read_latent_dir
from actvla.manifest.compositions import read_compositions
from actvla.manifest.db import Manifest
from actvla.policy.controller import PolicyController
from actvla.steering import Steered, strategy_of
from actvla.synthesis.grasp_map import base_grasps
from actvla.synthesis.lockstep import SteeredPolicyBatch
from actvla.synthesis.relabel import relabel_names
from schemas.compose import TaskRef
from schemas.evaluation import SteeringSpec, TaskSteering
from schemas.steering import RelabelParams
from schemas.synthesis import RelabelNames
from schemas.suite import SuiteSpec, TaskSpec

PAIRS_FILE = "pairs.csv"


def resolve_steering(
    manifest: Manifest, workspace: Path, spec: SteeringSpec, suite: SuiteSpec, tasks: list[TaskSpec]
) -> dict[str, TaskSteering]:
    """{instruction: base tasks and λ} for every task, or a ValueError naming those without."""
    known = _pairs_from_compositions(manifest, suite.name)
    known.update({k: v for k, v in _pairs_from_csv(suite).items() if k not in known})
    missing = [t.instruction for t in tasks if t.instruction not in known]
    if missing:
        raise ValueError(
            f"steering needs the base tasks (A, B) of every evaluated task, but suite {suite.name!r} has none for "
            f"{missing}: run `actvla compose` for it, or put a {PAIRS_FILE} (columns instruction, task_a_instruction, "
            f"task_b_instruction, lambda_policy_queries) next to its BDDL directory; or evaluate without steering"
        )
    strategy = spec.strategy
    out = {}
    for t in tasks:
        a, b, lam = known[t.instruction]
        if strategy.name == "relabel":
            out[t.instruction] = TaskSteering(task=t.instruction, base_a=a.instruction, base_b=b.instruction, lam=0,
                                              relabel=_relabel_names(workspace, t, a, b, suite, strategy))
            continue
        if not strategy.schedule:  # a strategy that switches on the episode's own events has no λ
            out[t.instruction] = TaskSteering(task=t.instruction, base_a=a.instruction, base_b=b.instruction, lam=0)
            continue
        lam = strategy.lam if strategy.lam is not None else lam
        if lam is None:
            raise ValueError(f"the composition {t.instruction!r} of suite {suite.name!r} has no λ; set the "
                             f"strategy's λ (strategy.lam=...)")
        out[t.instruction] = TaskSteering(task=t.instruction, base_a=a.instruction, base_b=b.instruction, lam=lam)
    return out


def _relabel_names(workspace: Path, task: TaskSpec, a: TaskRef, b: TaskRef, suite: SuiteSpec,
                   strategy: RelabelParams) -> RelabelNames:
    if not (a.suite and b.suite):
        raise ValueError(
            f"relabel steering reads the goals of {task.instruction!r}'s base tasks, but suite {suite.name!r} does not "
            f"say which suites they are from: add task_a_suite and task_b_suite columns to its {PAIRS_FILE}, or "
            "run `actvla compose` for it"
        )
    names = relabel_names(task.bddl_path, a, b, strategy.backdrop)
    if strategy.grasp_map == "off":
        return names
    return names.model_copy(update={"grasp": base_grasps(workspace, a, b)})


def _pairs_from_compositions(manifest: Manifest, suite_name: str) -> dict[str, tuple[TaskRef, TaskRef, int | None]]:
    return {
        c.instruction: (c.base_a, c.base_b, c.lambda_policy_queries)
        for c in read_compositions(manifest, ood_suite=suite_name, valid_only=True)
        if c.instruction
    }


def _pairs_from_csv(suite: SuiteSpec) -> dict[str, tuple[TaskRef, TaskRef, int | None]]:
    if suite.kind not in ("bddl_dir", "packaged"):
        return {}
    path = Path(suite.source).parent / PAIRS_FILE
    if not path.exists():
        return {}
    with path.open(newline="") as fh:
        rows = [r for r in csv.DictReader(fh) if r.get("suite", suite.name) == suite.name]
    return {
        " ".join(r["instruction"].split()).lower(): (
            TaskRef(suite=(r.get("task_a_suite") or "").strip(), instruction=r["task_a_instruction"].strip().lower()),
            TaskRef(suite=(r.get("task_b_suite") or "").strip(), instruction=r["task_b_instruction"].strip().lower()),
            int(r["lambda_policy_queries"]) if r.get("lambda_policy_queries") else None,
        )
        for r in rows
    }


def load_latents(spec: SteeringSpec, needed: set[str], n_layers: int) -> dict[str, torch.Tensor]:
    """The mean text latents of the base tasks `needed`, checked against the policy's depth."""
    path = Path(spec.latents_file)
    if not path.exists():
        raise FileNotFoundError(
            f"steering latents file {path} not found; capture the base tasks' mean text latents first "
            "(`actvla latents`, which writes <workspace>/latents/<checkpoint_id>/)"
        )
    # the latents stage's output (a directory of per-task safetensors files), or an ad-hoc torch file
    table = read_latent_dir(path) if path.is_dir() else torch.load(path, weights_only=True)
    if not isinstance(table, dict):
        raise ValueError(
            f"{path} must hold a dict {{instruction: tensor (n_layers, text_len, d)}}, got {type(table).__name__}"
        )
    missing = sorted(needed - set(table))
    if missing:
        raise ValueError(f"{path} has no latents for base tasks {missing}; it holds {sorted(table)}")
    out = {k: torch.as_tensor(table[k], dtype=torch.float32) for k in needed}
    for k, v in out.items():
        if v.dim() != 3 or v.shape[0] != n_layers:
            raise ValueError(
                f"latents of {k!r} in {path} have shape {tuple(v.shape)}; the policy needs ({n_layers}, text_len, d)"
            )
    return out


def _steered(instruction: str, spec: SteeringSpec, steer: TaskSteering | None,
             latents: dict[str, torch.Tensor] | None) -> Steered:
    if steer is None:
        raise ValueError(f"no resolved steering for {instruction!r}")
    pair = (latents[steer.base_a], latents[steer.base_b]) if spec.strategy.uses_latents else None
    return Steered(instruction, steer.base_a, steer.base_b, steer.lam, pair, steer.relabel)


def make_controller(policy, instruction: str, spec: SteeringSpec | None, steer: TaskSteering | None,
                    latents: dict[str, torch.Tensor] | None, n_execute: int | None = None):
    """The rollout controller of one task: the plain policy, or the spec's strategy."""
    if spec is None:
        return PolicyController(policy, instruction, n_execute=n_execute)
    return strategy_of(spec.strategy).single(policy, _steered(instruction, spec, steer, latents), n_execute)


def make_batch_controller(policy, instruction: str, spec: SteeringSpec | None, steer: TaskSteering | None,
                          latents: dict[str, torch.Tensor] | None, n_execute: int | None = None):
    """The lockstep counterpart of `make_controller`: one batched forward per query for several envs of a task."""
    if spec is None:
        return SteeredPolicyBatch(policy, instruction, None, n_execute)
    return strategy_of(spec.strategy).batch(policy, _steered(instruction, spec, steer, latents), n_execute)
