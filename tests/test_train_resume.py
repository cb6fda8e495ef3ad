"""A training killed part-way goes on from its last saved state to the weights of the run that was never killed."""
from __future__ import annotations

import csv
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from actvla.policy.resume import ResumePoint
from actvla.policy.train import train
from schemas.policy import get_preset, with_overrides
from test_camera_policy import write_camera_dataset

STEPS, EVERY = 400, 25
RECIPE = ["steps=400", "name=resume-test"]


def losses(record) -> list[str]:
    with open(Path(record.path) / "loss.csv", newline="") as fh:
        return [row[1] for row in csv.reader(fh)][1:]


def test_a_killed_training_goes_on_from_its_last_state_to_the_uninterrupted_weights(tmp_path):
    root = write_camera_dataset(tmp_path / "data" / "scripted", size=64, episodes=3)
    preset = with_overrides(get_preset("camera-smoke"), RECIPE)
    killed_ws = tmp_path / "killed"
    script = (f"from pathlib import Path\nfrom actvla.policy.train import train\n"
              f"from schemas.policy import get_preset, with_overrides\n"
              f"train(Path({str(killed_ws)!r}), [Path({str(root)!r})], with_overrides(get_preset('camera-smoke'), "
              f"{RECIPE!r}), seed=0, progress=False, save_every={EVERY})\n")
    proc = subprocess.Popen([sys.executable, "-c", script], env={**os.environ, "PYTHONPATH": os.getcwd()})
    saved, deadline = None, time.monotonic() + 300
    try:
        while time.monotonic() < deadline and proc.poll() is None:
            found = list((killed_ws / "checkpoints").glob("*.resume.pt"))
            if found and torch.load(found[0], weights_only=True)["step"] >= 2 * EVERY:
                saved = found[0]
                break
            time.sleep(0.2)
    finally:
        proc.kill()
        proc.wait()
    assert saved is not None, "the training saved no state to resume from before it ended"
    step = torch.load(saved, weights_only=True)["step"]
    assert EVERY * 2 <= step < STEPS and step % EVERY == 0
    assert not [p for p in (killed_ws / "checkpoints").iterdir() if p.is_dir()]  # killed before its checkpoint

    resumed = train(killed_ws, [root], preset, seed=0, progress=False, save_every=EVERY)
    whole = train(tmp_path / "whole", [root], preset, seed=0, progress=False)
    assert resumed.checkpoint_id == whole.checkpoint_id
    assert resumed.sha256 == whole.sha256  # bit for bit the uninterrupted weights
    assert losses(resumed) == losses(whole) and len(losses(whole)) == STEPS
    assert not saved.exists()  # cleared once the checkpoint is written
    assert resumed.steps == STEPS and resumed.train_wall_s > 0


def test_a_saved_state_that_does_not_fit_the_recipe_is_refused_naming_the_file(tmp_path):
    path = tmp_path / "x.resume.pt"
    model, other = torch.nn.Linear(3, 2), torch.nn.Linear(4, 2)
    opt = torch.optim.AdamW(model.parameters())
    ResumePoint(path).save(5, model, opt, {"batches": torch.Generator()}, [0.1] * 5, 1.0)
    with pytest.raises(ValueError, match=r"x\.resume\.pt does not load into this recipe.*delete it"):
        ResumePoint(path).load(other, torch.optim.AdamW(other.parameters()), {"batches": torch.Generator()})
    point = ResumePoint(path)
    assert point.load(model, opt, {"batches": torch.Generator()})[:2] == (5, [0.1] * 5)
    assert point.elapsed_before_s == 1.0
    assert ResumePoint(tmp_path / "none.pt").load(model, opt, {}) == (0, [], 0.0)
