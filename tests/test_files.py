"""The shared file helpers: a directory replaced whole or not at all (checkpoints, published checkpoints)."""
from __future__ import annotations

import pytest

from actvla.files import replaced_directory


def test_a_replaced_directory_appears_whole_and_a_failed_one_leaves_the_old_in_place(tmp_path):
    target = tmp_path / "ck"
    with replaced_directory(target) as tmp:
        (tmp / "weights").write_text("v1")
        assert not target.exists()  # nothing is visible while it is being filled
    assert (target / "weights").read_text() == "v1"

    with pytest.raises(RuntimeError, match="killed"):
        with replaced_directory(target) as tmp:
            (tmp / "weights").write_text("half")
            raise RuntimeError("killed mid-write")
    assert (target / "weights").read_text() == "v1"

    with replaced_directory(target) as tmp:
        (tmp / "other").write_text("v2")
    assert sorted(p.name for p in target.iterdir()) == ["other"]  # replaced, not merged
    assert [p.name for p in tmp_path.iterdir()] == ["ck"]  # no temporary or old copy left beside it
