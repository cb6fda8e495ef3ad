"""Resolve a SteeringSpec per evaluated task, and build the controller that applies it.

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
from actvla.policy.steering import TextSteering
from actvla.synthesis.lockstep import SteeredPolicyBatch
from actvla.synthesis.relabel import RelabeledController, RelabeledPolicyBatch, relabel_names
from schemas.compose import TaskRef
from schemas.evaluation import SteeringSpec, TaskSteering
from schemas.synthesis import RelabelNames
from schemas.suite import SuiteSpec, TaskSpec

PAIRS_FILE = "pairs.csv"


def resolve_steering(
    manifest: Manifest, spec: SteeringSpec, suite: SuiteSpec, tasks: list[TaskSpec]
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
    out = {}
    for t in tasks:
        a, b, lam = known[t.instruction]
        lam = spec.lam if spec.lam is not None else lam
        if spec.method == "relabel":
            out[t.instruction] = TaskSteering(task=t.instruction, base_a=a.instruction, base_b=b.instruction, lam=0,
                                              relabel=_relabel_names(t, a, b, suite, spec.relabel_backdrop))
            continue
        if lam is None:
            raise ValueError(f"the composition {t.instruction!r} of suite {suite.name!r} has no λ; pass SteeringSpec(lam=...)")
        out[t.instruction] = TaskSteering(task=t.instruction, base_a=a.instruction, base_b=b.instruction, lam=lam)
    return out


def _relabel_names(task: TaskSpec, a: TaskRef, b: TaskRef, suite: SuiteSpec, backdrop: bool) -> RelabelNames:
    if not (a.suite and b.suite):
        raise ValueError(
            f"relabel steering reads the goals of {task.instruction!r}'s base tasks, but suite {suite.name!r} does not "
            f"say which suites they are from: add task_a_suite and task_b_suite columns to its {PAIRS_FILE}, or "
            "run `actvla compose` for it"
        )
    return relabel_names(task.bddl_path, a, b, backdrop)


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


def make_controller(policy, instruction: str, spec: SteeringSpec | None, steer: TaskSteering | None,
                    latents: dict[str, torch.Tensor] | None, n_execute: int | None = None):
    """The rollout controller of one task: plain, text-latent steered, prompt-switched or relabeled."""
    if spec is None:
        return PolicyController(policy, instruction, n_execute=n_execute)
    if steer is None:
        raise ValueError(f"no resolved steering for {instruction!r}")
    if spec.method == "prompt_switch":
        q = spec.switch_query if spec.switch_query is not None else steer.lam
        return PolicyController(policy, steer.base_a, n_execute=n_execute, switch=(q, steer.base_b))
    if spec.method == "relabel":
        return RelabeledController(policy, steer.relabel, steer.base_a, steer.base_b, spec.relabel_lift_m, n_execute)
    t_a, t_b = latents[steer.base_a], latents[steer.base_b]
    text = TextSteering(t_a, t_b, lam=steer.lam, layers=spec.layers, mode=spec.mode, scale=spec.scale)
    return PolicyController(policy, instruction, n_execute=n_execute, steering=text)


def make_batch_controller(policy, instruction: str, spec: SteeringSpec | None, steer: TaskSteering | None,
                          latents: dict[str, torch.Tensor] | None, n_execute: int | None = None):
    """The lockstep counterpart of `make_controller`: one batched forward per query for several envs of a task."""
    if spec is None:
        return SteeredPolicyBatch(policy, instruction, None, n_execute)
    if steer is None:
        raise ValueError(f"no resolved steering for {instruction!r}")
    if spec.method == "prompt_switch":
        q = spec.switch_query if spec.switch_query is not None else steer.lam
        return SteeredPolicyBatch(policy, steer.base_a, None, n_execute, switch=(q, steer.base_b))
    if spec.method == "relabel":
        return RelabeledPolicyBatch(policy, steer.relabel, steer.base_a, steer.base_b, spec.relabel_lift_m, n_execute)
    t_a, t_b = latents[steer.base_a], latents[steer.base_b]
    text = TextSteering(t_a, t_b, lam=steer.lam, layers=spec.layers, mode=spec.mode, scale=spec.scale)
    return SteeredPolicyBatch(policy, instruction, text, n_execute)
