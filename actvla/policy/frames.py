"""Decoded camera frames of a LeRobot v3 dataset, cached once per dataset content and image size.

Training a camera policy reads every frame many times; decoding the videos every epoch would
cost more than the model. The cache holds one uint8 array per camera, (F, H, W, 3), in
(episode, frame) order — the order `load_frames` sorts the parquet rows in — and is named by
the dataset's fingerprint, so a dataset that grows gets a new cache. It is written to a
temporary file and renamed into place: a cache that exists is complete.
"""
from __future__ import annotations

import io
import json
import os
from pathlib import Path
from typing import Mapping

import av
import numpy as np
import pyarrow.parquet as pq
import torch
import torch.nn.functional as F
from tqdm import tqdm


def frame_cache(
    root: Path, keys: Mapping[str, str], image_size: int, fingerprint: str, cache_dir: Path, progress: bool = False,
) -> dict[str, np.ndarray]:
    """{camera key: (F, image_size, image_size, 3) uint8} of every frame of the dataset at `root`; `keys`: each
    camera's LeRobot dtype, 'video' (mp4 files) or 'image' (PNG bytes in the data parquet files)."""
    root = Path(root)
    cache_dir = Path(cache_dir)
    cache_dir.mkdir(parents=True, exist_ok=True)
    out = {}
    for key, dtype in keys.items():
        path = cache_dir / f"{fingerprint[:16]}-{key}-{image_size}.npy"
        if not path.exists():
            (_build if dtype == "video" else _build_from_images)(root, key, image_size, path, progress)
        out[key] = np.load(path, mmap_mode="r")
    return out


def _episodes(root: Path, key: str) -> list[tuple[int, int, Path, float]]:
    """(episode_index, length, video file, from_timestamp) per episode, by episode index."""
    files = sorted((root / "meta" / "episodes").glob("chunk-*/*.parquet"))
    if not files:
        raise FileNotFoundError(f"dataset {root} has no meta/episodes/chunk-*/*.parquet; was it finalized?")
    columns = ["episode_index", "length", f"videos/{key}/chunk_index", f"videos/{key}/file_index",
               f"videos/{key}/from_timestamp"]
    rows = []
    for f in files:
        schema = pq.read_schema(f)
        if missing := [c for c in columns if c not in schema.names]:
            raise ValueError(f"dataset {root}: {f.name} lacks {missing}: {key!r} is not a video feature of it")
        t = pq.read_table(f, columns=columns).to_pydict()
        for ep, length, chunk, file, start in zip(*(t[c] for c in columns)):
            video = root / "videos" / key / f"chunk-{chunk:03d}" / f"file-{file:03d}.mp4"
            rows.append((int(ep), int(length), video, float(start)))
    return sorted(rows)


def _build(root: Path, key: str, size: int, path: Path, progress: bool) -> None:
    fps = json.loads((root / "meta" / "info.json").read_text())["fps"]
    episodes = _episodes(root, key)
    total = sum(length for _, length, _, _ in episodes)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    cache = np.lib.format.open_memmap(tmp, mode="w+", dtype=np.uint8, shape=(total, size, size, 3))
    by_file: dict[Path, list[tuple[int, int, int]]] = {}
    offset = 0
    for _, length, video, start in episodes:
        by_file.setdefault(video, []).append((round(start * fps), length, offset))
        offset += length
    bar = tqdm(total=total, desc=f"decode {key.rsplit('.', 1)[-1]}", disable=not progress, unit="frame")
    try:
        for video, spans in by_file.items():
            target = {start + i: at + i for start, length, at in spans for i in range(length)}
            for index, frames in _decoded(video, size):
                for j, frame in enumerate(frames):
                    if (at := target.pop(index + j, None)) is not None:
                        cache[at] = frame
                bar.update(len(frames))
            if target:
                raise ValueError(f"{video} ends before frame {min(target)}, which the episode meta asks for: the "
                                 "dataset's videos and meta disagree")
        cache.flush()
        del cache
        os.replace(tmp, path)
    finally:
        bar.close()
        tmp.unlink(missing_ok=True)


def _build_from_images(root: Path, key: str, size: int, path: Path, progress: bool) -> None:
    """The cache of an image feature: PNG/JPEG bytes per row of the data files, in (episode, frame) order."""
    from PIL import Image

    files = sorted((root / "data").glob("chunk-*/*.parquet"))
    table = pq.ParquetDataset([str(f) for f in files]).read(columns=[key, "episode_index", "frame_index"])
    order = np.lexsort((table.column("frame_index").to_numpy(), table.column("episode_index").to_numpy()))
    cells = table.column(key).to_pylist()
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    cache = np.lib.format.open_memmap(tmp, mode="w+", dtype=np.uint8, shape=(len(order), size, size, 3))
    try:
        for start in tqdm(range(0, len(order), 256), desc=f"decode {key.rsplit('.', 1)[-1]}", disable=not progress):
            rows = order[start:start + 256]
            frames = np.stack([np.asarray(Image.open(io.BytesIO(cells[r]["bytes"])).convert("RGB")) for r in rows])
            cache[start:start + len(rows)] = _resized(frames, size)
        cache.flush()
        del cache
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def _decoded(video: Path, size: int, batch: int = 256):
    """(index of the first, (n, size, size, 3) uint8) per run of frames of one video file, area-resized
    when the file's frames have another size: a long file is never held whole."""
    with av.open(str(video)) as container:
        pending, first = [], 0
        for frame in container.decode(video=0):
            pending.append(frame.to_ndarray(format="rgb24"))
            if len(pending) == batch:
                yield first, _resized(np.stack(pending), size)
                first, pending = first + batch, []
        if pending:
            yield first, _resized(np.stack(pending), size)


def _resized(frames: np.ndarray, size: int) -> np.ndarray:
    if frames.shape[1:3] == (size, size):
        return frames
    t = F.interpolate(torch.from_numpy(frames).permute(0, 3, 1, 2).float(), size=(size, size), mode="area")
    return t.round().clamp(0, 255).to(torch.uint8).permute(0, 2, 3, 1).numpy()
