"""The latents stage: per-base-task mean text latents T of a checkpoint, with provenance.

For a base task, the policy (eval mode) runs over the first K frames of the first N of its
original demonstrations, prompted with the task's own instruction, and the residual stream
entering every layer is averaged at the text positions: T (n_layers, text_len, d). Each T
is one safetensors file `<workspace>/latents/<checkpoint_id>/<suite>__<task>.safetensors`
(tensor "latents", metadata naming task, checkpoint and latent_id) and a `latents` row.

Token positions: the tokenizer writes an instruction's words (text_encoder='minilm': [CLS],
its wordpieces, [SEP]) left-aligned into all `text_len` slots, padding after
(actvla.policy.text). T_A and T_B are therefore combined slot by slot over every slot,
padding included: slot k holds the k-th word (wordpiece) of each instruction, and slots
past the shorter one hold that instruction's padding states (the published code does the
same over its first 9 slots). No word alignment is attempted.
"""
from __future__ import annotations

import hashlib
import os
import re
from pathlib import Path
from typing import Iterator, Sequence

import numpy as np
import torch
from safetensors import safe_open
from safetensors.torch import save_file

from actvla.manifest.compositions import read_compositions
from actvla.manifest.db import open_manifest
from actvla.manifest.latents import get_latent, latents_of_checkpoint, record_latent
from actvla.policy.checkpoint import load_policy, read_record, sha256_file
from actvla.policy.data import CameraFrames, DatasetFrames, load_camera_frames, load_frames
from actvla.policy.steering import mean_text_latents
from actvla.workspace import dataset_root, frames_cache_dir
from schemas.compose import TaskRef
from schemas.synthesis import LatentConfig, LatentRecord

TENSOR = "latents"
_SLUG = re.compile(r"[^a-z0-9]+")


def latents_dir(workspace: Path, checkpoint_id: str) -> Path:
    return Path(workspace) / "latents" / checkpoint_id


def extract_latents(
    workspace: Path, checkpoint_dir: Path, tasks: Sequence[TaskRef], cfg: LatentConfig = LatentConfig()
) -> list[LatentRecord]:
    """Mean text latents of every task (suite + instruction) in `tasks`; reuses rows already computed."""
    workspace = Path(workspace)
    if not tasks:
        raise ValueError("no base tasks to extract latents for: name at least one (suite, instruction)")
    record = read_record(checkpoint_dir)
    policy = load_policy(checkpoint_dir)
    if policy.inputs.privileged and policy.inputs.image_size is not None:
        raise ValueError("the state-reading model's latents read state features only (observation='state')")
    frames_by_root: dict[Path, DatasetFrames | CameraFrames] = {}
    out: list[LatentRecord] = []
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        for ref in dict.fromkeys(tasks):
            frames, episodes = _demonstrations(workspace, ref, cfg, policy, frames_by_root)
            latent_id = _latent_id(record.sha256, ref, frames.fingerprint, episodes, cfg.frames_per_episode)
            with open_manifest(workspace) as manifest:
                known = get_latent(manifest, latent_id)
            if known is not None and _intact(workspace, known):
                out.append(known)
                continue
            index = _frame_index(frames, ref.instruction, episodes, cfg.frames_per_episode)
            mean = mean_text_latents(policy, _batches(frames, ref.instruction, index, cfg.batch_size))
            out.append(_store(workspace, record, ref, frames, episodes, len(index), cfg, latent_id, mean))
    finally:
        torch.set_num_threads(threads)
    return out


def composition_base_tasks(
    workspace: Path, ood_suites: Sequence[str] | None = None, tasks: Sequence[str] | None = None
) -> list[TaskRef]:
    """Base tasks (A and B) of the valid compositions of `ood_suites` (None: all): what needs latents.

    `tasks` (composed instructions) keeps only those compositions, as `synthesize(tasks=...)` does."""
    with open_manifest(workspace) as manifest:
        comps = [c for s in (ood_suites or [None]) for c in read_compositions(manifest, ood_suite=s, valid_only=True)]
    if not comps:
        wanted = list(ood_suites or ["any suite"])
        raise ValueError(
            f"no valid compositions of {wanted} in the manifest: run `actvla compose` first "
            "(composed suites are named as compose names them, e.g. libero_goal_ood)"
        )
    if tasks is not None:
        comps = select_compositions(comps, tasks)
    return list(dict.fromkeys(ref for c in comps for ref in (c.base_a, c.base_b)))


def select_compositions(comps: list, tasks: Sequence[str]) -> list:
    """The compositions whose instruction is one of `tasks`; a task matching none is an error naming the valid ones."""
    wanted = list(dict.fromkeys(tasks))
    missing = [t for t in wanted if t not in {c.instruction for c in comps}]
    if missing or not wanted:
        known = sorted({c.instruction for c in comps})
        raise ValueError(f"no valid composition has the instruction(s) {missing or wanted}; valid ones: {known}")
    return [c for c in comps if c.instruction in wanted]


def _demonstrations(workspace, ref: TaskRef, cfg: LatentConfig, policy, cache) -> tuple[DatasetFrames | CameraFrames, tuple[int, ...]]:
    """The first dataset (in `cfg.origins` order) holding episodes of the task, and its first N episodes, in the
    frame format the policy reads (its config's `model` says the sizes)."""
    looked = []
    for origin in cfg.origins:
        root = dataset_root(workspace, ref.suite, origin).resolve()
        looked.append(str(root))
        if not (root / "meta" / "info.json").exists():
            continue
        if root not in cache:
            model = policy.config.model
            cache[root] = (load_frames(root, model) if policy.inputs.privileged
                           else load_camera_frames(root, model, frames_cache_dir(workspace)))
        frames = cache[root]
        mask = np.asarray([t == ref.instruction for t in frames.tasks])
        if mask.any():
            episodes = tuple(int(e) for e in np.unique(frames.episode_index[mask])[: cfg.episodes])
            return frames, episodes
    raise ValueError(
        f"no original demonstrations of {ref.instruction!r} ({ref.suite}) in {looked}: record them first "
        f"(`actvla originals --suite {ref.suite} --task '{ref.instruction}'`) or ingest a dataset"
    )


def _frame_index(frames: DatasetFrames, instruction: str, episodes: tuple[int, ...], k: int) -> np.ndarray:
    """Rows of the first k frames of each episode (frames are in (episode, frame) order)."""
    rows = []
    for e in episodes:
        (mine,) = np.nonzero((frames.episode_index == e) & np.asarray([t == instruction for t in frames.tasks]))
        rows.append(mine[:k])
    return np.concatenate(rows)


def _batches(frames: DatasetFrames, instruction: str, index: np.ndarray, size: int) -> Iterator[dict]:
    for start in range(0, len(index), size):
        yield frames.batch(index[start:start + size], instruction)


def _latent_id(sha: str, ref: TaskRef, fingerprint: str, episodes: tuple[int, ...], k: int) -> str:
    key = "|".join([sha, ref.suite, ref.instruction, fingerprint, ",".join(map(str, episodes)), str(k)])
    return "lat-" + hashlib.sha256(key.encode()).hexdigest()[:16]


def _file_name(ref: TaskRef) -> str:
    return f"{ref.suite}__{_SLUG.sub('_', ref.instruction.lower()).strip('_')}.safetensors"


def _store(workspace, record, ref, frames, episodes, n_frames, cfg, latent_id, mean: torch.Tensor) -> LatentRecord:
    directory = latents_dir(workspace, record.checkpoint_id)
    directory.mkdir(parents=True, exist_ok=True)
    path = directory / _file_name(ref)
    tmp = directory / f".{path.name}.tmp-{os.getpid()}"
    metadata = {"latent_id": latent_id, "suite": ref.suite, "instruction": ref.instruction,
                "checkpoint_sha256": record.sha256, "checkpoint_id": record.checkpoint_id}
    save_file({TENSOR: mean.contiguous().float()}, str(tmp), metadata=metadata)
    os.replace(tmp, path)
    n_layers, text_len, d_model = mean.shape
    latent = LatentRecord(
        latent_id=latent_id, checkpoint_id=record.checkpoint_id, checkpoint_sha256=record.sha256, suite=ref.suite,
        instruction=ref.instruction, dataset_root=Path(frames.root).relative_to(workspace.resolve()).as_posix(),
        dataset_fingerprint=frames.fingerprint, episodes=episodes, frames=n_frames,
        frames_per_episode=cfg.frames_per_episode, n_layers=n_layers, text_len=text_len, d_model=d_model,
        path=path.relative_to(workspace).as_posix(), file_sha256=sha256_file(path),
    )
    with open_manifest(workspace) as manifest:
        record_latent(manifest, latent)
    return latent


def _intact(workspace: Path, record: LatentRecord) -> bool:
    path = Path(workspace) / record.path
    return path.exists() and sha256_file(path) == record.file_sha256


def read_latent_file(path: Path) -> tuple[dict[str, str], torch.Tensor]:
    """(metadata, T) of one latents file."""
    with safe_open(str(path), framework="pt") as fh:
        metadata = fh.metadata() or {}
        if TENSOR not in fh.keys() or "instruction" not in metadata:
            raise ValueError(f"{path} is not a latents file of `actvla latents` (no {TENSOR!r} tensor / instruction)")
        return metadata, fh.get_tensor(TENSOR)


def read_latent_dir(directory: Path) -> dict[str, torch.Tensor]:
    """{instruction: T} of every latents file in a latents stage directory (one checkpoint's)."""
    files = sorted(Path(directory).glob("*.safetensors"))
    if not files:
        raise FileNotFoundError(f"{directory} holds no .safetensors latents; run `actvla latents` first")
    out: dict[str, torch.Tensor] = {}
    for f in files:
        metadata, tensor = read_latent_file(f)
        out[metadata["instruction"]] = tensor
    return out


def latents_for(
    workspace: Path, checkpoint_sha256: str, instructions: Sequence[str]
) -> dict[str, tuple[LatentRecord, torch.Tensor]]:
    """{instruction: (record, T)} of one checkpoint, or a ValueError naming the tasks without latents."""
    with open_manifest(workspace) as manifest:
        known = latents_of_checkpoint(manifest, checkpoint_sha256)
    missing = sorted(set(instructions) - set(known))
    if missing:
        raise ValueError(
            f"no latents of checkpoint {checkpoint_sha256[:12]}… for base tasks {missing}: run "
            "`actvla latents` (actvla.latents.extract_latents) for them with this checkpoint first"
        )
    out = {}
    for instruction in dict.fromkeys(instructions):
        record = known[instruction]
        if not _intact(workspace, record):
            raise ValueError(
                f"latents file {Path(workspace) / record.path} of {instruction!r} is missing or altered "
                "(sha256 differs from the manifest); rerun `actvla latents`"
            )
        out[instruction] = (record, read_latent_file(Path(workspace) / record.path)[1])
    return out
