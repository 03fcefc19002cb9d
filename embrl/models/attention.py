"""SDPA for grouped-query models on CPU with a padding mask, without copying K/V to every head.

transformers' sdpa path expands K and V to all query heads (`repeat_kv`) whenever an attention mask is given,
because CUDA's fused kernels refuse grouped heads with a mask. torch's CPU kernels take them (`enable_gqa`), so on
CPU the copy is pure cost: for a left-padded decode batch it copies the whole KV cache at every step (4.6x slower
attention at 8 rows x 3,000 positions here; the hf engine's sampled batch was slower than one request at a time on
the long RFT prompts because of it). Registered as its own attention implementation; the masks are sdpa's.
"""

from __future__ import annotations

NAME = "embrl_cpu_sdpa"
_registered = False


def _forward(module, query, key, value, attention_mask, dropout: float = 0.0, scaling=None, is_causal=None, **kwargs):
    import torch
    from transformers.integrations.sdpa_attention import sdpa_attention_forward

    groups = getattr(module, "num_key_value_groups", 1)
    if attention_mask is None or groups == 1 or kwargs.get("position_bias") is not None or kwargs.get("cache") is not None \
            or query.device.type != "cpu" or torch.jit.is_tracing():
        return sdpa_attention_forward(module, query, key, value, attention_mask, dropout=dropout, scaling=scaling, is_causal=is_causal, **kwargs)
    out = torch.nn.functional.scaled_dot_product_attention(query, key, value, attn_mask=attention_mask, dropout_p=dropout, scale=scaling,
                                                           enable_gqa=True)
    return out.transpose(1, 2).contiguous(), None


def register() -> str:
    global _registered
    if not _registered:
        from transformers import AttentionInterface
        from transformers.integrations.sdpa_attention import sdpa_attention_forward  # noqa: F401  (fails early if absent)
        from transformers.masking_utils import AttentionMaskInterface, sdpa_mask

        AttentionInterface.register(NAME, _forward)
        AttentionMaskInterface.register(NAME, sdpa_mask)
        _registered = True
    return NAME


def use_cpu_gqa_sdpa(model) -> bool:
    """Switches a CPU model on sdpa to the grouped-head variant (numerically sdpa's). Returns whether it did."""
    cfg = model.config
    if getattr(cfg, "_attn_implementation", None) != "sdpa" or next(model.parameters()).device.type != "cpu":
        return False
    model.set_attn_implementation(register())
    return True
