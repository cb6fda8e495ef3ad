"""Forward pre-hooks on a policy's blocks: the one mechanism behind text-latent capture and steering.

Every policy here (ours, and LeRobot's π0/π0.5/SmolVLA through the adapter) steers the residual
stream entering a block at its text slots; they differ only in which blocks and which slots (and,
for SmolVLA, in writing into the hooked tensor itself), so the checks and the arithmetic live once, here.
"""
from __future__ import annotations

from contextlib import contextmanager
from typing import Callable, Iterable, Iterator, Literal, Mapping, Sequence

import torch

Hook = Callable[[torch.nn.Module, tuple], tuple | None]


@contextmanager
def pre_hooks(hooks: Iterable[tuple[torch.nn.Module, Hook]]) -> Iterator[None]:
    """Within the block, each (module, hook) pair is a forward pre-hook; all are removed on the way out."""
    handles = [module.register_forward_pre_hook(hook) for module, hook in hooks]
    try:
        yield
    finally:
        for handle in handles:
            handle.remove()


def steering_hooks(
    blocks: Sequence[torch.nn.Module], deltas_per_layer: Mapping[int, torch.Tensor], mode: Literal["add", "replace"],
    *, slots: Callable[[torch.Tensor], slice], text_len: int, width: int, in_place: bool = False,
) -> list[tuple[torch.nn.Module, Hook]]:
    """Pre-hooks giving block l's input h[:, slots(h)] += delta_l ('add') or := delta_l ('replace').

    Keys are block indices; values broadcast to (B, text_len, width). The delta is cast once per device and
    dtype the block sees, so a model on a GPU or in bfloat16 is steered by the same float32 latents.
    By default the block gets a steered copy; `in_place` writes into the tensor it is handed instead, for a
    hooked module whose caller goes on using that tensor (SmolVLM's `input_layernorm`, whose input is also
    the decoder layer's residual: actvla.policy.lerobot_vla.backbones).
    """
    if mode not in ("add", "replace"):
        raise ValueError(f"steering mode must be 'add' or 'replace', not {mode!r}")
    bad = [k for k in deltas_per_layer if not 0 <= int(k) < len(blocks)]
    if bad:
        raise ValueError(f"steering layers {bad} out of range: the model has blocks 0..{len(blocks) - 1}")

    def hook_for(delta: torch.Tensor) -> Hook:
        delta = torch.as_tensor(delta, dtype=torch.float32)
        if delta.shape[-2:] != (text_len, width):
            raise ValueError(f"steering delta has shape {tuple(delta.shape)}; expected (..., {text_len}, {width})")
        cast: dict = {}

        def hook(_module, args):
            x = args[0] if in_place else args[0].clone()
            key = (x.device, x.dtype)
            if key not in cast:
                cast[key] = delta.to(device=x.device, dtype=x.dtype)
            d, s = cast[key], slots(x)
            x[:, s] = x[:, s] + d if mode == "add" else d.expand_as(x[:, s])
            return None if in_place else (x, *args[1:])

        return hook

    return [(blocks[int(k)], hook_for(v)) for k, v in deltas_per_layer.items()]
