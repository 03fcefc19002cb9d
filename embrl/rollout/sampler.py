"""Batched sampling for the hf engine: every text request of an engine call in one left-padded decode loop.

`generate` per request (the engine's former path) pays its per-token overhead once per prompt group: with 16
groups of a short prompt that was 16 decode loops of batch 8 instead of one of batch 128, and the engine generated
at a third of TRL's speed (`make bench`, section trl short). Here a request's random draws come from its own
generator seeded with `sampling_seed(req)`, so its samples depend on the request alone, not on which requests share
the call (up to float rounding of the padded batch), as before. Tokens are drawn from the processed distribution
(temperature, then top-k, then top-p, renormalised) and each token's log-probability under it is returned: the
engines' log-prob convention (`embrl.rollout.processed`), without keeping the full-vocabulary scores of every step.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import List, Sequence

import torch

from embrl.rollout.processed import processed_log_softmax


@dataclass
class Drawn:
    ids: List[int]  # generated tokens, up to and including the stop token
    logprobs: List[float]
    finish: str  # "stop" or "length"


def _draw(logp: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
    """Inverse-CDF draw: the first token whose cumulative mass exceeds u * total (never a token of mass 0)."""
    cdf = logp.exp().cumsum(-1)
    v = (u * cdf[:, -1]).unsqueeze(-1)
    return torch.searchsorted(cdf, v, right=True).squeeze(-1).clamp_(max=logp.shape[-1] - 1)


def _merge_left_padded(parts, rows: Sequence[int], device: str):
    """Per-prompt DynamicCaches (rows[i] rows each) -> one cache, each row's keys and values right-aligned (left
    padding, zeros); returns it and each row's real length."""
    from transformers import DynamicCache

    lens = [c.get_seq_length() for c in parts]
    width = max(lens)
    merged = DynamicCache()
    for layer in range(len(parts[0].layers)):
        kv = []
        for which in ("keys", "values"):
            ts = [getattr(c.layers[layer], which) for c in parts]
            b, h, _, d = ts[0].shape
            out = ts[0].new_zeros((sum(t.shape[0] for t in ts), h, width, d))
            row = 0
            for t, L in zip(ts, lens):
                out[row: row + t.shape[0], :, width - L:] = t
                row += t.shape[0]
            kv.append(out)
        merged.update(kv[0], kv[1], layer)
    per_row = torch.tensor([L for L, r in zip(lens, rows) for _ in range(r)], device=device)
    return merged, per_row


@torch.no_grad()
def sample_requests(model, prompts: Sequence[List[int]], ns: Sequence[int], seeds: Sequence[int], temperature: float, top_p: float,
                    top_k: int, max_new_tokens: int, eos: Sequence[int], pad_id: int, share_prompt: bool = True,
                    device: str = "cpu", banned: Sequence[int] = ()) -> List[List[Drawn]]:
    """ns[i] samples of prompts[i] (token ids), each request drawing from torch.Generator(seeds[i]). With
    share_prompt each prompt is prefilled once and its cache copied to its samples (a group shares its prompt).
    `banned` ids get no mass (the vision placeholders: embrl.models.processor.VISION_TOKENS)."""
    P = len(prompts)
    share = share_prompt and min(len(p) for p in prompts) > 1
    # each prompt is prefilled alone: no padding, so the prefill keeps the causal kernel (a padded batch needs an
    # explicit mask, which on the ~3,000-token RFT prompts cost more than the whole decode); the caches are then
    # merged, left-padded, into one batch cache
    parts, first = [], []
    for p, n in zip(prompts, ns):
        x = torch.tensor([p[:-1]] if share else [p] * n, dtype=torch.long, device=device)
        res = model(input_ids=x, use_cache=True, logits_to_keep=1)
        parts.append(res.past_key_values)
        if not share:
            first.append(res.logits[:, -1])
    expand = torch.repeat_interleave(torch.arange(P), torch.tensor(list(ns))).to(device)  # row -> its prompt
    cache, lens = _merge_left_padded(parts, ns if not share else [1] * P, device)
    if share:
        cache.reorder_cache(expand)
        lens = lens[expand]
        cur, logits = torch.tensor([p[-1] for p in prompts], device=device)[expand].unsqueeze(-1), None
    else:
        logits = torch.cat(first)
    width = cache.get_seq_length()
    lengths = lens.clone()  # real tokens in each row's cache: the position of its next input
    mask = (torch.arange(width, device=device).unsqueeze(0) >= (width - lens).unsqueeze(-1)).long()
    if share:  # the pending input (the prompt's last token) has a column too
        mask = torch.cat([mask, torch.ones((len(lens), 1), dtype=mask.dtype, device=device)], -1)
    # no row padded (one prompt, or prompts of one length): no mask, so attention keeps its unmasked kernel
    padded = bool((lens != width).any())
    gens = [torch.Generator().manual_seed(int(s) & 0xFFFF_FFFF_FFFF_FFFF) for s in seeds]
    B = len(expand)
    active = torch.arange(B, device=device)  # the rows still generating, in order
    tokens = torch.full((B, max_new_tokens), pad_id, dtype=torch.long, device=device)
    logps = torch.zeros((B, max_new_tokens), dtype=torch.float32, device=device)
    done_at, finish = [max_new_tokens] * B, ["length"] * B
    eos_t = torch.tensor(list(eos) or [-1], device=device)
    banned_t = torch.tensor(list(banned), dtype=torch.long, device=device)
    for t in range(max_new_tokens):
        if logits is None:
            logits = model(input_ids=cur, attention_mask=mask if padded else None, position_ids=lengths[active].unsqueeze(-1),
                           past_key_values=cache, use_cache=True).logits[:, -1]
            lengths[active] += 1
        # every request draws n uniforms per step whatever has finished: its stream depends on it alone
        u = torch.cat([torch.rand(n, generator=g) for n, g in zip(ns, gens)]).to(device)[active]
        logits = logits.float()
        if len(banned_t):
            logits[:, banned_t] = float("-inf")
        lp = processed_log_softmax(logits, temperature, top_p, top_k)
        tok = _draw(lp, u)
        tokens[active, t] = tok
        logps[active, t] = lp.gather(-1, tok.unsqueeze(-1)).squeeze(-1)
        stopped = torch.isin(tok, eos_t)
        if bool(stopped.any()):
            for r in active[stopped].tolist():
                done_at[r], finish[r] = t + 1, "stop"
            if bool(stopped.all()):
                break
            # finished rows leave the batch: a plan that stops early costs nothing more
            sel = (~stopped).nonzero().squeeze(-1)
            cache.reorder_cache(sel)
            active, mask, tok = active[sel], mask[sel], tok[sel]
        if t == max_new_tokens - 1:
            break
        mask = torch.cat([mask, torch.ones((len(active), 1), dtype=mask.dtype, device=device)], -1)
        cur, logits = tok.unsqueeze(-1), None
    out: List[List[Drawn]] = []
    row = 0
    for n in ns:
        group = []
        for _ in range(n):
            k = done_at[row]
            group.append(Drawn(tokens[row, :k].tolist(), logps[row, :k].tolist(), finish[row]))
            row += 1
        out.append(group)
    return out
