"""Where each stage reads and writes inside a workspace directory."""
from __future__ import annotations

from pathlib import Path
from typing import Sequence

from schemas.pipeline import ORIGINAL_ORIGINS


def dataset_root(workspace: Path, suite: str, origin: str) -> Path:
    """LeRobot dataset of one suite and origin: `<workspace>/datasets/<suite>/<origin>`."""
    return Path(workspace) / "datasets" / suite / origin


def compositions_dir(workspace: Path, ood_suite: str) -> Path:
    return Path(workspace) / "compositions" / ood_suite


def composed_suite_name(workspace: Path, value: str) -> str:
    """The name of a composed suite given by name or by its folder `<workspace>/compositions/<name>`.

    Composed suites are keyed by name in the manifest, so any other directory is an error that says so."""
    path = Path(value)
    if not path.is_dir():
        return value
    if path.resolve() == compositions_dir(workspace, path.name).resolve():
        return path.name
    raise ValueError(
        f"{value!r} is a directory, not a composed suite of this workspace: give the suite's name as "
        f"`actvla compose` wrote it (a folder name under {Path(workspace) / 'compositions'}, e.g. libero_goal_ood)"
    )


def checkpoints_dir(workspace: Path) -> Path:
    return Path(workspace) / "checkpoints"


def frames_cache_dir(workspace: Path) -> Path:
    """Decoded camera frames per dataset content (actvla.policy.frames): rebuilt on demand, safe to delete."""
    return Path(workspace) / "cache" / "frames"


def runs_dir(workspace: Path) -> Path:
    """Scratch space of stages (staged trajectories, partial shards) that a rerun resumes from."""
    return Path(workspace) / "runs"


def dataset_roots(workspace: Path, origins: Sequence[str] = tuple(ORIGINAL_ORIGINS)) -> list[Path]:
    """The workspace's LeRobot datasets of these origins (those with a meta/info.json), suite by suite.

    Originals only unless `origins` names "synthetic": a policy trained on a workspace's synthetic
    demos is arm (c), not (a), so they are never picked up by default (nor are teacher datasets, origin
    "teacher": arm (c'), named by their roots)."""
    base = Path(workspace) / "datasets"
    roots = sorted(p.parent.parent for p in base.glob("*/*/meta/info.json") if p.parent.parent.name in origins)
    if not roots:
        raise FileNotFoundError(
            f"no {'/'.join(origins)} datasets under {base}; record originals first, e.g. "
            "`actvla originals --suite libero_goal`"
        )
    return roots
