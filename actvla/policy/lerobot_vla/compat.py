"""One shim for a transformers newer than lerobot[pi] pins (transformers>=5.4,<5.6 in lerobot 0.6.1).

From transformers 5.6 on, `masking_utils.create_causal_mask` takes `cache=` and no `cache_position`;
LeRobot 0.6.1's `pi_gemma.PiGemmaModel.forward` still passes `cache_position=` and
`past_key_values=`, so every π0/π0.5 prefix pass fails with a TypeError. π0/π0.5 hand it a
ready 4-d mask, which it returns unchanged, so translating the keywords is exact. Applied only
when the installed signature lacks `cache_position` (with the pinned transformers it is a no-op).
"""
from __future__ import annotations

import inspect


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
