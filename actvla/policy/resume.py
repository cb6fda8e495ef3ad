"""Where a training keeps going from when it is killed: its full state every few hundred steps.

A training runs for tens of minutes on a CPU, long enough to be cut off (a session ending, a laptop
sleeping, a worker restarted). `fit` saves, every `every` steps, what the next step depends on: the
weights, the optimiser's moments, the step, the losses so far, the batch sampler's and the
augmentation's generators and torch's global RNG. Rerun with the same recipe, seed and data (the same
checkpoint id), the training loads it and goes on; the result is the uninterrupted run's, bit for bit
(tests/test_train_resume.py). The file is written atomically and removed once the checkpoint is written.
"""
from __future__ import annotations

import os
from pathlib import Path

import torch

RESUME_EVERY_STEPS = 250  # ~1 min of the camera preset on 2 cores; a save costs well under a second


class ResumePoint:
    """The saved state of one training (`path`), written every `every` steps."""

    def __init__(self, path: Path, every: int = RESUME_EVERY_STEPS):
        if every < 1:
            raise ValueError(f"resume state every {every} steps: give at least 1")
        self.path = Path(path)
        self.every = every
        self.elapsed_before_s = 0.0  # the training seconds the loaded state had taken

    def due(self, done: int, total: int) -> bool:
        """Whether to save after `done` of `total` steps (never after the last: the checkpoint follows)."""
        return done % self.every == 0 and done < total

    def save(self, done: int, model: torch.nn.Module, optimizer: torch.optim.Optimizer,
             generators: dict[str, torch.Generator], losses: list[float], elapsed_s: float) -> None:
        state = {"step": done, "model": model.state_dict(), "optimizer": optimizer.state_dict(),
                 "generators": {k: g.get_state() for k, g in generators.items()},
                 "torch_rng": torch.get_rng_state(), "losses": losses, "elapsed_s": elapsed_s}
        self.path.parent.mkdir(parents=True, exist_ok=True)
        tmp = self.path.with_name(f".{self.path.name}.tmp-{os.getpid()}")
        torch.save(state, tmp)
        os.replace(tmp, self.path)

    def load(self, model: torch.nn.Module, optimizer: torch.optim.Optimizer,
             generators: dict[str, torch.Generator]) -> tuple[int, list[float], float]:
        """Restore a saved state into these objects: (steps done, losses so far, seconds spent); (0, [], 0) if
        there is none."""
        if not self.path.exists():
            return 0, [], 0.0
        try:
            state = torch.load(self.path, weights_only=True)
            model.load_state_dict(state["model"])
        except Exception as e:  # a file another version of the code wrote: refuse, naming the fix
            why = " ".join(str(e).split())
            raise ValueError(f"the saved training state {self.path} does not load into this recipe ({why}); delete it "
                             "to train from the start") from e
        optimizer.load_state_dict(state["optimizer"])
        for k, g in generators.items():
            g.set_state(state["generators"][k])
        torch.set_rng_state(state["torch_rng"])
        self.elapsed_before_s = float(state["elapsed_s"])
        return int(state["step"]), list(state["losses"]), self.elapsed_before_s

    def clear(self) -> None:
        self.path.unlink(missing_ok=True)
