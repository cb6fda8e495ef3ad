"""The project's shared reference OOD suites (../shared/reference/libero_ood), which a bare clone lacks.

Tests that read them skip with this reason instead of failing with FileNotFoundError.
"""
from __future__ import annotations

import pytest

from actvla.compose.reference import DEFAULT_PAIRS

REFERENCE_OOD = DEFAULT_PAIRS.parent
needs_reference = pytest.mark.skipif(
    not REFERENCE_OOD.is_dir(), reason=f"needs the shared reference OOD suites at {REFERENCE_OOD} (the repo's ../shared)"
)
