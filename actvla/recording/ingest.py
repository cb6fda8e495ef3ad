"""Register a user's LeRobot v3 LIBERO dataset as a suite's original demos.

The source is copied (never modified) into ``<workspace>/datasets/<suite>/ingested`` with
the public LIBERO feature names mapped to ours, then every episode enters the manifest
with origin ``ingested``. The copy is built beside the target and renamed into place, so
a failed ingest leaves nothing behind; a repeated ingest of the same dataset is a no-op.
"""
from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import pyarrow.parquet as pq

from actvla.manifest.db import open_manifest
from actvla.manifest.episodes import code_version, insert_attempts, register_named_suite
from actvla.recording.features import IMAGE_KEYS
from actvla.recording.writer import lock_dataset
from actvla.workspace import dataset_root
from schemas.episode import EpisodeAttempt, Origin, Verdict
from schemas.recording import IngestResult

AGENTVIEW, WRIST = IMAGE_KEYS["agentview"], IMAGE_KEYS["robot0_eye_in_hand"]
# our name -> names used by public LeRobot LIBERO datasets (ours first)
ALIASES = {
    AGENTVIEW: (AGENTVIEW, "image", "observation.images.agentview"),
    WRIST: (WRIST, "wrist_image", "observation.images.image2", "observation.images.wrist"),
    "observation.state": ("observation.state", "state"),
    "action": ("action", "actions"),
}
EXPECTED = {
    AGENTVIEW: "an image or video feature of shape (H, W, 3)",
    WRIST: "an image or video feature of shape (H, W, 3)",
    "observation.state": "float32 of shape (8,): eef position, eef axis-angle, gripper qpos",
    "action": "float32 of shape (7,): delta eef pose and gripper",
}


class IncompatibleDataset(ValueError):
    """The source dataset lacks or mis-shapes a feature a LIBERO dataset must have."""


def ingest_lerobot_dataset(src_root: Path, repo_id: str, workspace: Path, suite: str) -> IngestResult:
    """Validate, map and copy `src_root`, then enter its episodes in the manifest."""
    src_root = Path(src_root)
    info = _load_info(src_root)
    renames = feature_renames(info["features"], src_root)
    dest = dataset_root(Path(workspace), suite, Origin.INGESTED.value)
    rel_root = dest.relative_to(Path(workspace)).as_posix()
    # the manifest is locked per statement only, so the dataset's own lock keeps ingests apart
    with lock_dataset(dest), open_manifest(Path(workspace)) as manifest:
        already = manifest.fetchone("SELECT count(*) FROM episodes WHERE dataset_root = ?", [rel_root])[0]
        if dest.exists() and already == 0:
            shutil.rmtree(dest)  # an ingest killed after the copy, before its manifest rows: redo it
        if dest.exists():
            if already == info["total_episodes"] and _same_source(dest, src_root):
                return _result(suite, repo_id, rel_root, dest, renames, already_ingested=True)
            raise ValueError(
                f"{dest} already holds an ingested dataset ({already} manifest rows); ingest into another "
                f"suite name, or delete {dest} and its rows (DELETE FROM episodes WHERE dataset_root = '{rel_root}')"
            )
        _copy_mapped(src_root, dest, renames)
        tasks = _episode_tasks(dest)
        register_named_suite(
            manifest, suite, kind="ingested", source=f"{repo_id} ({src_root.resolve()})",
            step_budget=_step_budget(suite), instructions=sorted(set(tasks.values())),
        )
        lengths = _episode_lengths(dest)
        insert_attempts(manifest, [
            EpisodeAttempt(
                episode_uid=f"{suite}/ingested/{index:06d}", suite=suite, task=tasks[index],
                origin=Origin.INGESTED, seed=-1, init_state_id=-1, success=True, steps=lengths[index],
                step_budget=_step_budget(suite), verdict=Verdict.ACCEPTED, reason=f"ingested from {repo_id}",
                dataset_root=rel_root, dataset_episode_index=index, code_version=code_version(),
                run_id=f"ingest:{repo_id}",
            )
            for index in sorted(tasks)
        ])
    return _result(suite, repo_id, rel_root, dest, renames)


def feature_renames(features: dict, src_root: Path) -> dict[str, str]:
    """source name -> our name for every required feature; raises naming what is wrong."""
    renames: dict[str, str] = {}
    for ours, candidates in ALIASES.items():
        found = [c for c in candidates if c in features]
        if not found:
            raise IncompatibleDataset(
                f"{src_root}: missing feature {ours!r} (also looked for {', '.join(candidates[1:])}); "
                f"expected {EXPECTED[ours]}. Found features: {', '.join(sorted(features))}"
            )
        name = found[0]
        problem = _feature_problem(ours, features[name])
        if problem:
            raise IncompatibleDataset(
                f"{src_root}: feature {name!r} {problem}; expected {EXPECTED[ours]} (for {ours!r})"
            )
        if name != ours:
            renames[name] = ours
    return renames


def _feature_problem(ours: str, spec: dict) -> str:
    shape = tuple(spec.get("shape", ()))
    if ours in (AGENTVIEW, WRIST):
        if spec.get("dtype") not in ("image", "video"):
            return f"has dtype {spec.get('dtype')!r}"
        if len(shape) != 3 or shape[2] != 3:
            return f"has shape {shape}"
        return ""
    want = (8,) if ours == "observation.state" else (7,)
    if spec.get("dtype") != "float32":
        return f"has dtype {spec.get('dtype')!r}"
    if shape != want:
        return f"has shape {shape}"
    return ""


def _load_info(src_root: Path) -> dict:
    path = src_root / "meta" / "info.json"
    if not path.exists():
        raise IncompatibleDataset(
            f"{src_root} is not a LeRobot dataset (no meta/info.json); pass the directory that holds meta/ and data/"
        )
    info = json.loads(path.read_text())
    version = str(info.get("codebase_version", ""))
    if not version.startswith("v3"):
        raise IncompatibleDataset(
            f"{src_root} is a LeRobot {version or 'unknown-version'} dataset; this needs v3.x. Convert it with "
            "`python -m lerobot.scripts.convert_dataset_v21_to_v30` first"
        )
    if not info.get("total_episodes"):
        raise IncompatibleDataset(f"{src_root} holds no episodes")
    return info


def _copy_mapped(src: Path, dest: Path, renames: dict[str, str]) -> None:
    """Copy src to a temporary sibling of dest, rename features there, move it into place."""
    tmp = dest.with_name(dest.name + f".ingest-{os.getpid()}")
    shutil.rmtree(tmp, ignore_errors=True)
    try:
        dest.parent.mkdir(parents=True, exist_ok=True)
        shutil.copytree(src, tmp, ignore=shutil.ignore_patterns(".cache", "images"))
        if renames:
            _rename_features(tmp, renames)
        os.rename(tmp, dest)
    except OSError as exc:
        shutil.rmtree(tmp, ignore_errors=True)
        raise PermissionError(
            f"cannot write {dest} ({exc.strerror}: {exc.filename}); pass a writable --workspace"
        ) from exc
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def _rename_features(root: Path, renames: dict[str, str]) -> None:
    info_path = root / "meta" / "info.json"
    info = json.loads(info_path.read_text())
    info["features"] = {renames.get(k, k): v for k, v in info["features"].items()}
    info_path.write_text(json.dumps(info, indent=4))
    stats_path = root / "meta" / "stats.json"
    if stats_path.exists():
        stats = json.loads(stats_path.read_text())
        stats_path.write_text(json.dumps({renames.get(k, k): v for k, v in stats.items()}, indent=4))
    for old, new in renames.items():
        if (root / "videos" / old).exists():
            os.rename(root / "videos" / old, root / "videos" / new)
    for path in sorted((root / "data").rglob("*.parquet")) + sorted((root / "meta" / "episodes").rglob("*.parquet")):
        _rename_parquet_columns(path, renames)


def _rename_parquet_columns(path: Path, renames: dict[str, str]) -> None:
    """Rename columns `old`, `stats/old/...`, `videos/old/...` (and the embedded HF features)."""
    table = pq.read_table(path)

    def mapped(column: str) -> str:
        for old, new in renames.items():
            if column == old:
                return new
            for prefix in ("stats/", "videos/"):
                if column.startswith(f"{prefix}{old}/"):
                    return prefix + new + column[len(prefix) + len(old):]
        return column

    table = table.rename_columns([mapped(c) for c in table.column_names])
    meta = dict(table.schema.metadata or {})
    if b"huggingface" in meta:
        hf = json.loads(meta[b"huggingface"])
        if "features" in hf.get("info", {}):
            hf["info"]["features"] = {mapped(k): v for k, v in hf["info"]["features"].items()}
        meta[b"huggingface"] = json.dumps(hf).encode()
        table = table.replace_schema_metadata(meta)
    pq.write_table(table, path)


def _episode_tasks(root: Path) -> dict[int, str]:
    """episode index -> its (first) task string, from meta/episodes."""
    out: dict[int, str] = {}
    for path in sorted((root / "meta" / "episodes").rglob("*.parquet")):
        t = pq.read_table(path, columns=["episode_index", "tasks"]).to_pydict()
        for index, tasks in zip(t["episode_index"], t["tasks"]):
            out[int(index)] = str(tasks[0]).strip().lower()
    return out


def _episode_lengths(root: Path) -> dict[int, int]:
    out: dict[int, int] = {}
    for path in sorted((root / "meta" / "episodes").rglob("*.parquet")):
        t = pq.read_table(path, columns=["episode_index", "length"]).to_pydict()
        out.update({int(i): int(n) for i, n in zip(t["episode_index"], t["length"])})
    return out


def _same_source(dest: Path, src: Path) -> bool:
    a = json.loads((dest / "meta" / "info.json").read_text())
    b = json.loads((src / "meta" / "info.json").read_text())
    return (a["total_episodes"], a["total_frames"]) == (b["total_episodes"], b["total_frames"])


def _step_budget(suite: str) -> int:
    from actvla.sim.suites import step_budget_for

    return step_budget_for(suite)


def _result(suite, repo_id, rel_root, dest, renames, *, already_ingested=False) -> IngestResult:
    info = json.loads((dest / "meta" / "info.json").read_text())
    return IngestResult(
        suite=suite, repo_id=repo_id, dataset_root=rel_root, episodes=info["total_episodes"],
        frames=info["total_frames"], tasks=tuple(sorted(set(_episode_tasks(dest).values()))),
        renamed_features=renames, already_ingested=already_ingested,
    )
