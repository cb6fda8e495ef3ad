"""Shims for a transformers newer than lerobot pins (transformers>=5.4,<5.6 in lerobot 0.6.1), each a no-op
with the pinned version.

π0/π0.5. From transformers 5.6 on, `masking_utils.create_causal_mask` takes `cache=` and no `cache_position`;
LeRobot 0.6.1's `pi_gemma.PiGemmaModel.forward` still passes `cache_position=` and
`past_key_values=`, so every π0/π0.5 prefix pass fails with a TypeError. π0/π0.5 hand it a
ready 4-d mask, which it returns unchanged, so translating the keywords is exact. Applied only
when the installed signature lacks `cache_position`.

SmolVLA. Between denoising steps `VLAFlowMatching.denoise_step` calls `DynamicCache.crop(prefix_len)`,
the legacy meaning of a positive argument: keep the first `prefix_len` positions of each layer (its
self-attention layers appended the suffix's K/V; its cross-attention layers only read the cache). Newer
transformers take only a negative count of positions to drop and raise on a positive one. The shim gives
SmolVLA's cache the legacy meaning (each layer longer than `prefix_len` drops its excess), exactly what
the pinned version does; it is installed only when the installed cache refuses a positive crop.
"""
from __future__ import annotations

import inspect

import torch


def ensure_pi_gemma_compat() -> bool:
    """Patch lerobot.policies.pi_gemma.create_causal_mask if needed; True when the shim is in place."""
    from lerobot.policies import pi_gemma

    real = pi_gemma.create_causal_mask
    if getattr(real, "_actvla_compat", False):
        return True
    target = inspect.unwrap(real)
    params = inspect.signature(target).parameters
    if "cache_position" in params or "cache" not in params:
        return False

    def create_causal_mask(*args, cache_position=None, past_key_values=None, **kwargs):
        kwargs.setdefault("cache", past_key_values)
        return target(*args, **kwargs)

    create_causal_mask._actvla_compat = True
    pi_gemma.create_causal_mask = create_causal_mask
    return True


def ensure_smolvla_compat() -> bool:
    """Give lerobot.policies.smolvla's DynamicCache the legacy `crop(max_length)` if needed; True when in place."""
    from lerobot.policies.smolvla import smolvlm_with_expert as swe

    if getattr(swe.DynamicCache, "_actvla_compat", False):
        return True
    probe = swe.DynamicCache()
    probe.update(torch.zeros(1, 1, 2, 1), torch.zeros(1, 1, 2, 1), 0)
    try:
        probe.crop(1)
    except (ValueError, RuntimeError):
        pass
    else:
        return False

    class DynamicCache(swe.DynamicCache):
        _actvla_compat = True

        def crop(self, max_length: int) -> None:
            if max_length < 0:
                return super().crop(max_length)
            for layer in self.layers:
                excess = layer.get_seq_length() - max_length
                if excess > 0:
                    layer.crop(-excess)

    swe.DynamicCache = DynamicCache
    return True
