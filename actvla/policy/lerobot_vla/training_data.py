"""What a LeRobot checkpoint was trained on, as checkpoint records name it (DatasetSlice: root, episodes).

The held-out rule is checked on a checkpoint's training episodes (actvla.evaluation.scenes,
`actvla audit`), so a LeRobot checkpoint's record lists them too:

- a checkpoint our retraining made carries `TRAINING_DATA_FILE` beside its weights: the slices of the
  datasets merged for it, its start's training dataset and the synthetic episodes (the merged copy is
  lerobot-train's input, not an episode source of the manifest);
- any other one: its `train_config.json`'s dataset (`dataset.episodes`, else every episode) where that
  dataset is on this machine; else nothing is known and the record lists none.

A slice's episodes are compared with the manifest's only where its root lies in the workspace (episodes
recorded or ingested there); the fingerprint (the dataset's files) is cached while they are unchanged.
"""
from __future__ import annotations

import json
from functools import lru_cache
from pathlib import Path
from typing import Sequence

from actvla.files import write_atomic
from actvla.policy.lerobot_vla.training import read_train_config, training_dataset_root
from schemas.policy import DatasetSlice

TRAINING_DATA_FILE = "actvla_training_data.json"


def dataset_slice(root: Path, episodes: Sequence[int] | None = None) -> DatasetSlice:
    """`episodes` of the LeRobot dataset at `root` (every one when None or empty)."""
    from actvla.policy.data import data_files

    root = Path(root).resolve()
    listing = tuple((str(f), f.stat().st_size, f.stat().st_mtime_ns) for f in [root / "meta" / "info.json",
                                                                             *data_files(root)])
    return _slice(str(root), tuple(sorted({int(e) for e in episodes or ()})), listing)


@lru_cache(maxsize=32)
def _slice(root: str, episodes: tuple[int, ...], listing: tuple) -> DatasetSlice:
    import numpy as np
    import pyarrow.parquet as pq

    from actvla.policy.data import data_files, fingerprint

    index = np.concatenate([pq.read_table(f, columns=["episode_index"]).column(0).to_numpy()
                            for f in data_files(Path(root))])
    chosen = episodes or tuple(int(e) for e in np.unique(index))
    return DatasetSlice(root=root, fingerprint=fingerprint(Path(root)), episodes=chosen,
                        frames=int(np.isin(index, chosen).sum()), instances=())


def training_data(directory: Path) -> tuple[DatasetSlice, ...]:
    """The slices a LeRobot checkpoint directory was trained on (module docstring); () when unknown."""
    directory = Path(directory)
    written = directory / TRAINING_DATA_FILE
    if written.is_file():
        return tuple(DatasetSlice.model_validate(d) for d in json.loads(written.read_text()))
    train = read_train_config(directory)
    root = training_dataset_root(train) if train else None
    if root is None or not (root / "meta" / "info.json").is_file():
        return ()
    return (dataset_slice(root, (train.get("dataset") or {}).get("episodes") or ()),)


def write_training_data(directory: Path, slices: Sequence[DatasetSlice]) -> None:
    """Name the data of a checkpoint our retraining made, beside its weights (not one of its hashed files)."""
    write_atomic(Path(directory) / TRAINING_DATA_FILE,
                 json.dumps([s.model_dump(mode="json") for s in slices], indent=2) + "\n")
