"""The reference OOD suites the package ships (actvla/benchmarks/libero_ood), as tests read them."""
from __future__ import annotations

from actvla.benchmarks import LIBERO_OOD

REFERENCE_OOD = LIBERO_OOD
