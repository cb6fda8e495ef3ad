"""Register a user's LeRobot v3 LIBERO dataset as a suite's original demos.

The source is copied (never modified) into ``<workspace>/datasets/<suite>/ingested`` with
the public LIBERO feature names mapped to ours, then every episode enters the manifest
with origin ``ingested``. The copy is built beside the target and renamed into place, so
a failed ingest leaves nothing behind. A source is known by its content (`source_sha256`):
ingesting the same dataset again is a no-op, a different one into the same suite is a
conflict unless re-ingesting is asked for. Before anything is written, every episode's
instruction must be one of the suite's tasks, and the fps and image sizes those of the
suite's other originals.
"""
from __future__ import annotations

import hashlib
import json
import os
import shutil
from pathlib import Path

import pyarrow.parquet as pq

from actvla.manifest.db import MANIFEST_FILE, Manifest, open_manifest
from actvla.manifest.episodes import (
    ORIGINAL_ORIGINS, code_version, insert_attempts, register_named_suite, register_suite,
)
from actvla.manifest.ingests import IngestRecord, forget_ingest, ingests, record_ingest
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
# What a trainer's model may miss, in words (the rest are named by feature).
FEATURE_WORDS = {"observation.objects": "the pose of every scene object", "observation.joint_pos": "joint positions"}


class IncompatibleDataset(ValueError):
    """The source dataset lacks or mis-shapes a feature a LIBERO dataset must have, or does not fit the suite."""


class IngestConflict(ValueError):
    """The target already holds another source's episodes (or the repo id names another dataset)."""


def ingest_lerobot_dataset(
    src_root: Path, repo_id: str, workspace: Path, suite: str, *, reingest: bool = False,
    register_unknown_tasks: bool = False,
) -> IngestResult:
    """Validate, map and copy `src_root`, then enter its episodes in the manifest.

    `reingest`: replace a different dataset ingested into this suite before (its episode rows go);
    `register_unknown_tasks`: enter instructions the suite lacks as new tasks instead of refusing."""
    src_root, workspace = Path(src_root), Path(workspace)
    info = _load_info(src_root)
    renames = feature_renames(info["features"], src_root)
    tasks, unknown = match_instructions(_episode_tasks(src_root), suite, workspace, src_root, register_unknown_tasks)
    check_matches_originals(info, renames, workspace, suite, src_root)
    sha = source_sha256(src_root)
    dest = dataset_root(workspace, suite, Origin.INGESTED.value)
    rel_root = dest.relative_to(workspace).as_posix()
    # the manifest is locked per statement only, so the dataset's own lock keeps ingests apart
    with lock_dataset(dest), open_manifest(workspace) as manifest:
        _check_repo_id(manifest, repo_id, sha, rel_root, src_root)
        already = manifest.fetchone("SELECT count(*) FROM episodes WHERE dataset_root = ?", [rel_root])[0]
        if dest.exists() and already == 0:
            shutil.rmtree(dest)  # an ingest killed after the copy, before its manifest rows: redo it
        if dest.exists():
            (before,) = ingests(manifest, dataset_root=rel_root) or (None,)
            if before is not None and before.content_sha256 == sha:
                return _result(suite, before.repo_id, rel_root, dest, renames, sha, tasks, unknown, already_ingested=True)
            if not reingest:
                raise IngestConflict(_conflict_message(before, already, repo_id, src_root, sha, dest))
            forget_ingest(manifest, rel_root)
            shutil.rmtree(dest)
        _copy_mapped(src_root, dest, renames)
        _register_tasks(manifest, suite, repo_id, src_root, sorted(set(tasks.values())), unknown)
        lengths = _episode_lengths(dest)
        record_ingest(manifest, IngestRecord(
            dataset_root=rel_root, suite=suite, repo_id=repo_id, source_path=str(src_root.resolve()),
            content_sha256=sha, episodes=info["total_episodes"], frames=info["total_frames"], fps=float(info["fps"]),
        ))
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
    return _result(suite, repo_id, rel_root, dest, renames, sha, tasks, unknown)


def source_sha256(src_root: Path) -> str:
    """sha256 over the data parquet files and meta/info.json, meta/episodes, meta/tasks (path and
    content of each): what makes two datasets the same, whatever their names or sizes. Videos are
    left out (large, and the data files index them)."""
    files = [src_root / "meta" / "info.json"]
    for pattern in ("data/**/*.parquet", "meta/episodes/**/*.parquet", "meta/tasks.*"):
        files += sorted(src_root.glob(pattern))
    digest = hashlib.sha256()
    for path in files:
        with open(path, "rb") as fh:
            file_sha = hashlib.file_digest(fh, "sha256").hexdigest()
        digest.update(f"{path.relative_to(src_root).as_posix()}\0{file_sha}\n".encode())
    return digest.hexdigest()


def normal_instruction(text: str) -> str:
    """Instructions compare lower-cased with runs of whitespace as one space."""
    return " ".join(str(text).split()).lower()


def match_instructions(
    episode_tasks: dict[int, list[str]], suite: str, workspace: Path, src_root: Path, register_unknown: bool,
) -> tuple[dict[int, str], tuple[str, ...]]:
    """episode index -> the suite's instruction it names, and the instructions the suite lacks
    (entered only with `register_unknown`; otherwise refused, naming them)."""
    known = {normal_instruction(i): i for i in suite_instructions(suite, workspace)}
    unknown = sorted({normal_instruction(t) for ts in episode_tasks.values() for t in ts} - known.keys())
    if unknown and not register_unknown:
        listed = "\n  ".join(sorted(known.values())) or "(none: it is neither a LIBERO suite nor in this workspace)"
        raise IncompatibleDataset(
            f"{src_root}: {len(unknown)} instruction(s) are no task of suite {suite!r}: "
            + "; ".join(repr(u) for u in unknown)
            + f". Fix the dataset's tasks, ingest into the suite they belong to, or enter them as new tasks "
            f"with register_unknown_tasks=True (`actvla ingest --register-unknown-tasks`). The suite's tasks:\n  {listed}"
        )
    matched = {i: known.get(normal_instruction(ts[0]), normal_instruction(ts[0])) for i, ts in episode_tasks.items()}
    return matched, tuple(unknown)


def suite_instructions(suite: str, workspace: Path) -> set[str]:
    """The instructions of a LIBERO suite of that name and of the workspace's tasks rows of it."""
    spec = libero_suite(suite)
    out = {t.instruction for t in spec.tasks} if spec else set()
    if (workspace / MANIFEST_FILE).exists():
        with open_manifest(workspace, read_only=True) as manifest:
            out |= {r[0] for r in manifest.fetchall("SELECT instruction FROM tasks WHERE suite = ?", [suite])}
    return out


def libero_suite(name: str):
    """The LIBERO benchmark suite of this name (SuiteSpec), or None for any other name."""
    from libero.libero import benchmark

    from actvla.sim.suites import load_suite

    return load_suite(name) if name in benchmark.get_benchmark_dict() else None


def check_matches_originals(info: dict, renames: dict[str, str], workspace: Path, suite: str, src_root: Path) -> None:
    """Refuse a source whose fps or camera image size differ from the suite's other originals: the
    trainer reads consecutive frames as control steps and images at one size, so a mix would be misread."""
    for origin in (o for o in ORIGINAL_ORIGINS if o != Origin.INGESTED):
        root = dataset_root(workspace, suite, origin.value)
        if not (root / "meta" / "info.json").exists():
            continue
        theirs = json.loads((root / "meta" / "info.json").read_text())
        if float(info["fps"]) != float(theirs["fps"]):
            raise IncompatibleDataset(
                f"{src_root} is recorded at {info['fps']:g} fps, the {origin.value} originals of {suite} ({root}) at "
                f"{theirs['fps']:g} fps: the trainer reads consecutive frames as control steps, so the two would "
                f"teach actions at two speeds. Resample the dataset to {theirs['fps']:g} fps first, or ingest it "
                "into another workspace"
            )
        ours = {renames.get(k, k): v for k, v in info["features"].items()}
        for camera in (AGENTVIEW, WRIST):
            a, b = ours.get(camera, {}).get("shape"), theirs["features"].get(camera, {}).get("shape")
            if a and b and list(a) != list(b):
                raise IncompatibleDataset(
                    f"{src_root}: camera {camera!r} has images of shape {tuple(a)}, the {origin.value} originals of "
                    f"{suite} ({root}) {tuple(b)}: an image policy would be trained on two scales. Resize the "
                    f"images to {tuple(b)[:2]} first, or ingest the dataset into another workspace"
                )


def trainability(features: dict) -> tuple[tuple[str, ...], str]:
    """Training presets whose model finds every feature it needs (as `actvla train` checks them), and a
    sentence saying so, or what each lacks: said at ingest rather than found out in `train`."""
    from actvla.policy.data import required_features
    from schemas.policy import PRESETS

    missing: dict[tuple[str, ...], list[str]] = {}
    for name, preset in PRESETS.items():
        lacks = tuple(f for f, n in required_features(preset.model).items()
                      if f not in features or (n is not None and list(features[f].get("shape") or []) != [n]))
        missing.setdefault(lacks, []).append(name)
    able = tuple(missing.pop((), []))
    why = "; ".join(
        f"{', '.join(names)} need{'s' if len(names) == 1 else ''} "
        + ", ".join(f"{f} ({FEATURE_WORDS[f]})" if f in FEATURE_WORDS else f for f in lacks)
        for lacks, names in missing.items()
    )
    if not able:
        return able, (f"no policy of actvla can train on this dataset yet: the training presets {why}, which it "
                      "lacks; `actvla train` would refuse it")
    return able, f"trainable with the training presets {', '.join(able)}" + (f" (not: {why})" if why else "")


def _register_tasks(manifest: Manifest, suite: str, repo_id: str, src_root: Path, instructions: list[str],
                    unknown: tuple[str, ...]) -> None:
    """A LIBERO suite enters as itself (kind 'libero'; the ingested tasks with name and BDDL file), any
    other name as kind 'ingested'; instructions the suite lacked enter as tasks without a BDDL file."""
    spec = libero_suite(suite)
    if spec is not None:
        ingested = tuple(t for t in spec.tasks if t.instruction in instructions)
        register_suite(manifest, spec.model_copy(update={"tasks": ingested}))
    register_named_suite(
        manifest, suite, kind="ingested", source=f"{repo_id} ({src_root.resolve()})",
        step_budget=_step_budget(suite), instructions=list(unknown) if spec else instructions,
    )


def _check_repo_id(manifest: Manifest, repo_id: str, sha: str, rel_root: str, src_root: Path) -> None:
    """One repo id names one dataset: another content under a name ingested elsewhere is refused."""
    for other in ingests(manifest, repo_id=repo_id):
        if other.dataset_root != rel_root and other.content_sha256 != sha:
            raise IngestConflict(
                f"repo id {repo_id!r} already names another dataset, ingested from {other.source_path} into "
                f"{other.dataset_root} (content sha256 {other.content_sha256[:12]}); {src_root} has content "
                f"sha256 {sha[:12]}. Give this dataset its own repo id (e.g. {repo_id}-v2)"
            )


def _conflict_message(before: IngestRecord | None, rows: int, repo_id: str, src_root: Path, sha: str, dest: Path) -> str:
    """Name both datasets and how to replace the first on request."""
    held = (f"{before.repo_id!r} from {before.source_path} (content sha256 {before.content_sha256[:12]})"
            if before else "a dataset ingested by an older actvla, which kept no content hash to compare")
    return (
        f"{dest} already holds {held}, {rows} episodes in the manifest; {repo_id!r} from {src_root} (content "
        f"sha256 {sha[:12]}) is a different dataset. Ingest it into another suite or workspace, or replace the "
        "earlier one and its episode rows with reingest=True (`actvla ingest --reingest`)"
    )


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


def _episode_tasks(root: Path) -> dict[int, list[str]]:
    """episode index -> its task strings as written, from meta/episodes."""
    out: dict[int, list[str]] = {}
    for path in sorted((root / "meta" / "episodes").rglob("*.parquet")):
        t = pq.read_table(path, columns=["episode_index", "tasks"]).to_pydict()
        for index, tasks in zip(t["episode_index"], t["tasks"]):
            out[int(index)] = [str(task) for task in tasks]
    return out


def _episode_lengths(root: Path) -> dict[int, int]:
    out: dict[int, int] = {}
    for path in sorted((root / "meta" / "episodes").rglob("*.parquet")):
        t = pq.read_table(path, columns=["episode_index", "length"]).to_pydict()
        out.update({int(i): int(n) for i, n in zip(t["episode_index"], t["length"])})
    return out


def _step_budget(suite: str) -> int:
    from actvla.sim.suites import step_budget_for

    return step_budget_for(suite)


def _result(suite, repo_id, rel_root, dest, renames, sha, tasks, unknown, *, already_ingested=False) -> IngestResult:
    info = json.loads((dest / "meta" / "info.json").read_text())
    able, note = trainability(info["features"])
    return IngestResult(
        suite=suite, repo_id=repo_id, dataset_root=rel_root, episodes=info["total_episodes"],
        frames=info["total_frames"], tasks=tuple(sorted(set(tasks.values()))), renamed_features=renames,
        already_ingested=already_ingested, content_sha256=sha, unregistered_tasks=unknown,
        trainable_presets=able, training_note=note,
    )
