"""Behaviour cloning of the compact VLA from one or more LeRobot datasets, one recipe for all.

`train(workspace, dataset_roots, preset, seed)` checks every dataset first, then trains
(L1/L2 on normalised action chunks, padded chunk tails masked), writes the checkpoint
atomically and records it in the manifest. The checkpoint id hashes preset, seed and the
datasets' content and episodes, so a rerun on the same data returns the existing one.
"""
from __future__ import annotations

import csv
import hashlib
import json
import math
import tempfile
import time
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Sequence

import numpy as np
import torch
import torch.nn.functional as F
from tqdm import tqdm

from actvla.manifest.checkpoints import record_checkpoint
from actvla.manifest.db import open_manifest
from actvla.manifest.episodes import ORIGINAL_ORIGINS, code_version
from actvla.policy.camera_vla.processing_camera_vla import CameraFeaturizer
from actvla.policy.camera_vla.training_camera_vla import CameraTrainingTensors, camera_config
from actvla.policy.checkpoint import build_policy, read_record, write_checkpoint
from actvla.policy.data import CameraFrames, DatasetFrames, chunk_indices, load_camera_frames, load_frames
from actvla.policy.distractors import DistractorBank
from actvla.policy.resume import RESUME_EVERY_STEPS, ResumePoint
from actvla.policy.featurize import Featurizer, compute_stats, object_poses, placed, proprio_array
from actvla.policy.text import text_inputs_for
from actvla.policy.tokenizer import WordTokenizer
from actvla.manifest.synthesis import synthetic_share
from actvla.synthesis.plan import base_suite_of
from actvla.workspace import checkpoints_dir, dataset_root, frames_cache_dir
from schemas.policy import CameraModelConfig, CheckpointRecord, ModelConfig, PolicyConfig, TrainPreset, get_preset


def train(
    workspace: Path,
    dataset_roots: Sequence[Path],
    preset: str | TrainPreset = "default",
    seed: int = 0,
    *,
    progress: bool = True,
    num_threads: int = 1,
    allow_imbalance: bool = False,
    episodes: Mapping[Path, Iterable[int]] | None = None,
    save_every: int = RESUME_EVERY_STEPS,
) -> CheckpointRecord:
    """Train (or find the already trained) checkpoint of `preset` + `seed` on these datasets.

    A training that was killed goes on from its last saved state (`<checkpoint id>.resume.pt` beside
    the checkpoints, every `save_every` steps; actvla.policy.resume), to the same weights.

    `episodes`: for some of the roots, the only episodes to train on (the others train on all);
    the checkpoint id and record name the episodes taken.

    A synthetic dataset is only mixed in at parity with its base suite's originals (see
    `check_parity`) unless `allow_imbalance`.

    `num_threads`: torch intra-op threads while training. One thread measured ~6x faster than
    two on this 2-core machine when other work shares the cores (bench/bench_train.py).
    """
    preset = get_preset(preset) if isinstance(preset, str) else preset
    camera = isinstance(preset.model, CameraModelConfig)
    if not camera and preset.model.observation == "image":
        raise ValueError(
            "the state-reading model trains on state features only (observation='state'); the camera-only "
            "model is the camera_vla presets (--preset camera)"
        )
    if num_threads < 1:
        raise ValueError(f"num_threads is {num_threads}: torch needs at least 1 thread to train (--threads 1 or 2)")
    roots = [Path(r).resolve() for r in dataset_roots]
    if not roots:
        raise ValueError("no datasets to train on: pass at least one LeRobot dataset root")
    if len(set(roots)) != len(roots):
        raise ValueError(f"a dataset root is listed twice: {[str(r) for r in roots]}")
    subsets = {Path(r).resolve(): list(e) for r, e in (episodes or {}).items()}
    if unknown := sorted(str(r) for r in set(subsets) - set(roots)):
        raise ValueError(f"episodes are given for {unknown}, which are not among the datasets to train on: "
                         "list those roots as datasets too, or drop their episodes")
    check_one_rate(roots)
    check_parity(workspace, roots, allow_imbalance, subsets)
    if camera:  # decodes each dataset's cameras into the frame cache once
        cache = frames_cache_dir(workspace)
        datasets = [load_camera_frames(r, preset.model, cache, subsets.get(r), progress) for r in roots]
    else:
        datasets = [load_frames(r, preset.model, subsets.get(r)) for r in roots]  # validates features before any work
    for d in datasets:
        if len(d) == 0:
            raise ValueError(f"dataset {d.root} has no frames")
    checkpoint_id = _checkpoint_id(preset, seed, datasets)
    target = checkpoints_dir(workspace) / checkpoint_id
    if target.exists():
        record = read_record(target)
    else:
        threads = torch.get_num_threads()
        torch.set_num_threads(num_threads)
        try:
            record = _fit_and_save(target, checkpoint_id, preset, seed, datasets, progress, save_every)
        finally:
            torch.set_num_threads(threads)
    with open_manifest(workspace) as manifest:
        record_checkpoint(manifest, record)
    return record


def _checkpoint_id(preset: TrainPreset, seed: int, datasets: list[DatasetFrames] | list[CameraFrames]) -> str:
    # a recipe field added later is hashed only when set, so checkpoints trained before it keep their ids
    exclude: dict = {}
    if preset.distractors == 0:
        exclude["distractors"] = True
    if isinstance(preset.model, ModelConfig) and not preset.model.finger_motion:
        exclude["model"] = {"finger_motion"}
    h = hashlib.sha256(preset.model_dump_json(exclude=exclude or None).encode())
    h.update(str(seed).encode())
    for d in datasets:
        h.update(d.describe().model_dump_json(include={"fingerprint", "episodes"}).encode())
    return f"{preset.name}-seed{seed}-{h.hexdigest()[:10]}"


def build_config(preset: TrainPreset, datasets: list[DatasetFrames]) -> PolicyConfig:
    """Vocabulary, instance list and normalisation stats from the training data."""
    m = preset.model
    tasks = sorted({t for d in datasets for t in d.tasks})
    instances = sorted({i for d in datasets for i in d.instances})
    vocab = WordTokenizer.build(tasks, instances, m.max_text_len).vocab
    proprio = np.concatenate([proprio_array(d.batch(), m) for d in datasets])
    poses = np.concatenate([_present_positions(d) for d in datasets])
    actions = np.concatenate([d.action for d in datasets])
    stats = compute_stats(proprio, poses, actions)
    config = PolicyConfig(model=m, vocab=tuple(vocab), instances=tuple(instances), stats=stats)
    text = text_inputs_for(config)
    for t in tasks:
        text.check(t)  # raises on an instruction longer than the text slots
    return config


def _present_positions(d: DatasetFrames) -> np.ndarray:
    """(M, 3) positions of the instances present in their frames (absent ones are written as zeros)."""
    poses = object_poses(d.batch())
    return poses[placed(poses)][:, :3]


class TrainingTensors:
    """All frames as padded tensors, plus each frame's action-chunk indices and pad mask.

    Inputs that repeat across frames are kept once and gathered per batch: the text inputs per
    distinct task of a dataset, the object identities per dataset (per frame, MiniLM states
    would take gigabytes: slots × 384 floats × ~10^5 frames).
    """

    def __init__(self, featurizer: Featurizer, datasets: list[DatasetFrames], chunk_len: int):
        self.featurizer = featurizer
        n_max = max(len(d.instances) for d in datasets)
        frames, texts, identities = [], [], []
        text_row, dataset_row = [], []
        actions, chunk_idx, chunk_pad, offset, n_texts = [], [], [], 0, 0
        for i, d in enumerate(datasets):
            identity = featurizer.instance_tensors(d.instances)
            obs = featurizer.observation(d.batch())
            frames.append({k: _pad_objects(k, v, n_max) for k, v in obs.items() if k not in identity})
            identities.append({k: _pad_objects(k, v[None], n_max)[0] for k, v in identity.items()})
            unique = sorted(set(d.tasks))
            texts.append(featurizer.instructions(unique))
            row_of = {t: n_texts + j for j, t in enumerate(unique)}
            text_row.append(np.array([row_of[t] for t in d.tasks], dtype=np.int64))
            n_texts += len(unique)
            dataset_row.append(np.full(len(d), i, dtype=np.int64))
            actions.append(featurizer.normalize_actions(d.action))
            idx, pad = chunk_indices(d.episode_index, chunk_len)
            chunk_idx.append(idx + offset)
            chunk_pad.append(pad)
            offset += len(d)
        self.inputs = {k: torch.cat([f[k] for f in frames]).contiguous() for k in frames[0]}
        self.texts = {k: torch.cat([t[k] for t in texts]) for k in texts[0]}
        self.identities = {k: torch.stack([t[k] for t in identities]) for k in identities[0]}
        self.text_row = torch.from_numpy(np.concatenate(text_row))
        self.dataset_row = torch.from_numpy(np.concatenate(dataset_row))
        self.eef = torch.from_numpy(np.concatenate([d.state[:, :3] for d in datasets]).astype(np.float32))
        self.actions = torch.from_numpy(np.concatenate(actions).astype(np.float32))
        self.chunk_idx = torch.from_numpy(np.concatenate(chunk_idx))
        self.chunk_valid = torch.from_numpy(~np.concatenate(chunk_pad))

    def __len__(self) -> int:
        return len(self.actions)

    def batch(self, idx: torch.Tensor) -> tuple[dict[str, torch.Tensor], torch.Tensor, torch.Tensor]:
        inputs = {k: v[idx] for k, v in self.inputs.items()}
        inputs.update({k: v[self.text_row[idx]] for k, v in self.texts.items()})
        inputs.update({k: v[self.dataset_row[idx]] for k, v in self.identities.items()})
        return inputs, self.actions[self.chunk_idx[idx]], self.chunk_valid[idx]


def _pad_objects(key: str, value: torch.Tensor, n_max: int) -> torch.Tensor:
    if not key.startswith("object"):
        return value
    missing = n_max - value.shape[1]
    if missing == 0:
        return value.contiguous()
    pad = torch.zeros((value.shape[0], missing, *value.shape[2:]), dtype=value.dtype)
    return torch.cat([value, pad], 1)  # zeros: object_mask False, words <pad>


def _lr_at(step: int, preset: TrainPreset) -> float:
    if step < preset.warmup_steps:
        return preset.lr * (step + 1) / preset.warmup_steps
    progress = (step - preset.warmup_steps) / max(1, preset.steps - preset.warmup_steps)
    return preset.lr * 0.5 * (1 + math.cos(math.pi * progress))


def check_one_rate(roots: Sequence[Path]) -> None:
    """Refuse datasets recorded at different fps: one chunk of actions would span different times in each."""
    rates = {r: json.loads((r / "meta" / "info.json").read_text()).get("fps") for r in roots
             if (r / "meta" / "info.json").exists()}
    if len(set(rates.values())) > 1:
        listed = ", ".join(f"{r} at {fps} fps" for r, fps in rates.items())
        raise ValueError(f"these datasets were recorded at different rates ({listed}): an action chunk would span "
                         "different times in each; resample them to one fps or train on one rate")


PARITY_LIMIT = 1.25  # synthetic episodes of one composed task per original episode of a base task a mix may hold
GENERATED_ORIGINS = ("synthetic", "teacher")  # datasets held to parity, each counted on its own origin


def check_parity(
    workspace: Path, roots: Sequence[Path], allow_imbalance: bool,
    episodes: Mapping[Path, Sequence[int]] | None = None, limit: float = PARITY_LIMIT,
) -> None:
    """Refuse original + synthetic mixes the method did not validate: a composed task with more synthetic
    episodes than `limit` × its base suite's originals per task (the method's parity, per task: ≈30–40
    synthetic demos per composition beside ≈30–40 originals per base task), or synthetic data without
    those originals in the mix. A teacher dataset (`datasets/<ood>/teacher`) is held to the same rule,
    its teacher episodes counted per composed task.

    `episodes`: the only episodes the mix takes of some roots (an iteration chain's slice of a synthetic
    dataset that other chains record into too): those count, not the whole dataset."""
    episodes = episodes or {}
    # teacher data (actvla.teacher: another policy's rollouts replayed with cameras) is held to the same parity,
    # counted on its own origin: it is never counted as synthetic
    generated = [r for r in roots if r.name in GENERATED_ORIGINS]
    if not generated or allow_imbalance:
        return
    with open_manifest(workspace) as manifest:
        for root in generated:
            ood, origin = root.parent.name, root.name
            base = base_suite_of(manifest, ood)
            originals = [dataset_root(workspace, base, o.value).resolve() for o in ORIGINAL_ORIGINS] if base else []
            if not any(o in roots for o in originals):
                raise ValueError(
                    f"{root} is {origin} data of {ood} but the mix lacks its base suite's originals "
                    f"({base or 'unknown base suite'}): add {originals[0] if originals else 'them'} or pass "
                    "allow_imbalance=True (--allow-imbalance)"
                )
            found = synthetic_share(manifest, ood, base, episodes.get(root), origin=origin)
            if found is not None and found[0] > limit:
                share, task = found
                raise ValueError(
                    f"{ood} holds {share:.2f} {origin} episodes per original episode of {base} for {task!r} (its "
                    f"{origin} episodes over the originals per task of {base}), above parity (≤ {limit}): lower the "
                    f"{'synthesis target' if origin == 'synthetic' else 'teacher episodes taken'} or pass "
                    "allow_imbalance=True (--allow-imbalance)"
                )


def chunk_loss(pred: torch.Tensor, target: torch.Tensor, valid: torch.Tensor, preset: TrainPreset) -> torch.Tensor:
    """Mean L1/L2 over the valid chunk steps; the gripper channel by cross-entropy when it is a logit."""
    mask = valid.unsqueeze(-1).float()
    classify = preset.model.gripper == "classify"
    arm_pred, arm_target = (pred[..., :-1], target[..., :-1]) if classify else (pred, target)
    err = arm_pred - arm_target
    err = err.abs() if preset.loss == "l1" else err.square()
    loss = (err * mask).sum() / (mask.sum() * err.shape[-1])
    if classify:
        bce = F.binary_cross_entropy_with_logits(pred[..., -1], target[..., -1], reduction="none")
        loss = loss + preset.gripper_loss_weight * (bce * valid).sum() / valid.sum()
    return loss


def fit(
    model: torch.nn.Module, data: TrainingTensors | CameraTrainingTensors, preset: TrainPreset, seed: int, progress: bool = True,
    distractors: DistractorBank | None = None, resume: ResumePoint | None = None,
) -> list[float]:
    """The optimisation loop; returns the per-step loss. `distractors`: phantoms added to every batch.
    `resume`: go on from its saved state, if any, and save the state there every `resume.every` steps."""
    gen = torch.Generator().manual_seed(seed)
    opt = torch.optim.AdamW(model.parameters(), lr=preset.lr, weight_decay=preset.weight_decay)
    generators = {"batches": gen, **({"data": data.generator} if hasattr(data, "generator") else {})}
    first, losses, elapsed = resume.load(model, opt, generators) if resume else (0, [], 0.0)
    start = time.perf_counter() - elapsed
    model.train()
    bar = tqdm(range(first, preset.steps), desc=f"train {preset.name}", disable=not progress, mininterval=2.0,
               initial=first, total=preset.steps)
    for step in bar:
        idx = torch.randint(len(data), (preset.batch_size,), generator=gen)
        inputs, target, valid = data.batch(idx)
        if distractors is not None:
            inputs = distractors.add(inputs, data.eef[idx], data.dataset_row[idx], gen)
        if preset.scene_shift_m > 0:
            delta = (2 * torch.rand(len(idx), 3, generator=gen) - 1) * preset.scene_shift_m
            inputs = data.featurizer.shifted(inputs, delta * torch.tensor([1.0, 1.0, 0.0]))
        if preset.obs_noise_std > 0:
            for key in ("proprio", "objects") if "objects" in inputs else ("proprio",):
                inputs[key] = inputs[key] + preset.obs_noise_std * torch.randn(inputs[key].shape, generator=gen)
        loss = chunk_loss(model(inputs), target, valid, preset)
        for group in opt.param_groups:
            group["lr"] = _lr_at(step, preset)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), preset.grad_clip)
        opt.step()
        losses.append(float(loss.detach()))
        if step % 50 == 0:
            bar.set_postfix(loss=f"{losses[-1]:.4f}")
        if resume and resume.due(step + 1, preset.steps):
            resume.save(step + 1, model, opt, generators, losses, time.perf_counter() - start)
    model.eval()
    return losses


def _fit_and_save(
    target: Path, checkpoint_id: str, preset: TrainPreset, seed: int, datasets: list[DatasetFrames], progress: bool,
    save_every: int,
) -> CheckpointRecord:
    torch.manual_seed(seed)
    bank = None
    if isinstance(preset.model, CameraModelConfig):
        config = camera_config(preset, datasets)
        data = CameraTrainingTensors(CameraFeaturizer(config), datasets, preset.model.chunk_len, seed)
    else:
        config = build_config(preset, datasets)
        featurizer = Featurizer(config)
        data = TrainingTensors(featurizer, datasets, preset.model.chunk_len)
        bank = DistractorBank(featurizer, datasets, preset.distractors, seed) if preset.distractors else None
    policy = build_policy(config)
    resume = ResumePoint(target.with_name(f"{checkpoint_id}.resume.pt"), save_every)
    start = time.perf_counter()
    losses = fit(policy.model, data, preset, seed, progress, distractors=bank, resume=resume)
    wall = time.perf_counter() - start + resume.elapsed_before_s
    record = CheckpointRecord(
        checkpoint_id=checkpoint_id,
        path="",
        sha256="",
        preset=preset.name,
        seed=seed,
        steps=preset.steps,
        final_loss=float(np.mean(losses[-max(1, len(losses) // 20):])),
        train_wall_s=wall,
        samples_per_s=preset.steps * preset.batch_size / wall,
        datasets=tuple(d.describe() for d in datasets),
        code_version=code_version(),
        recipe=preset,
    )
    with tempfile.TemporaryDirectory() as tmp:
        curve_csv, curve_png = Path(tmp) / "loss.csv", Path(tmp) / "loss.png"
        write_loss_curve(losses, curve_csv, curve_png, title=checkpoint_id)
        target.parent.mkdir(parents=True, exist_ok=True)
        record = write_checkpoint(target, policy, record, {"loss.csv": curve_csv, "loss.png": curve_png})
    resume.clear()
    return record


def write_loss_curve(losses: list[float], csv_path: Path, png_path: Path, title: str) -> None:
    with open(csv_path, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["step", "loss"])
        w.writerows(enumerate(losses))
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3.5))
    ax.plot(losses, lw=0.6, alpha=0.5, label="step")
    window = max(1, len(losses) // 50)
    if window > 1:
        smooth = np.convolve(losses, np.ones(window) / window, mode="valid")
        ax.plot(np.arange(window - 1, len(losses)), smooth, lw=1.5, label=f"mean of {window}")
    ax.set(xlabel="step", ylabel="BC loss (normalised actions)", title=title, yscale="log")
    ax.legend()
    fig.tight_layout()
    fig.savefig(png_path, dpi=100)
    plt.close(fig)
