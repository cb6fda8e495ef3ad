"""Benchmarks that ship inside the package: the reference OOD suites of the ACT-VLA paper.

`libero_ood/` holds LIBERO-Goal-OOD and LIBERO-Spatial-OOD as BDDL files, `pairs.csv` (each
task's base tasks A and B and the published λ) and, beside each BDDL file, its held-out
evaluation scenes (`<task>.init.npz`, see actvla.benchmarks.held_out). Provenance:
libero_ood/README.md.
"""
from __future__ import annotations

from pathlib import Path

LIBERO_OOD = Path(__file__).resolve().parent / "libero_ood"
PAIRS_CSV = LIBERO_OOD / "pairs.csv"
PACKAGED_SUITES = {p.name: p for p in sorted(LIBERO_OOD.iterdir()) if p.is_dir()}
INIT_SUFFIX = ".init.npz"


def init_file(bddl_file: Path) -> Path:
    """Where a BDDL file's shipped init states sit: `<stem>.init.npz` beside it."""
    return Path(bddl_file).with_suffix(INIT_SUFFIX)
