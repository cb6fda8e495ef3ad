"""`python -m actvla.policy.lerobot_vla.train_main ARGS`: lerobot-train (`lerobot.scripts.lerobot_train.main`, every
argument its own) in a process that first applies what π0/π0.5 need to run here: the shim for this venv's
transformers (compat.py) and, when `--policy.path` is a tiny test checkpoint, its architecture (tiny.py)."""
from __future__ import annotations

import json
import sys
from contextlib import nullcontext
from pathlib import Path


def main() -> None:
    from lerobot.configs.parser import parse_arg

    from actvla.policy.lerobot_vla.compat import ensure_pi_gemma_compat
    from actvla.policy.lerobot_vla.tiny import read_tiny, tiny_architecture

    ensure_pi_gemma_compat()
    policy = parse_arg("policy.path", sys.argv[1:])
    tiny = read_tiny(Path(policy)) if policy else None
    kind = json.loads((Path(policy) / "config.json").read_text())["type"] if tiny is not None else None
    with tiny_architecture(kind, tiny) if tiny is not None else nullcontext():
        from lerobot.scripts.lerobot_train import main as lerobot_train

        lerobot_train()


if __name__ == "__main__":
    main()
