"""transformers `generate` as a rollout engine (CPU or GPU; text or Qwen2.5-VL with pixel_values/image_grid_thw)."""

from __future__ import annotations

import json
from typing import Any, Dict, List

import torch

from embrl.models.attention import use_cpu_gqa_sdpa
from embrl.models.processor import VLProcessor, chat_text, load_processor, tokenizer_of, vision_token_ids
from embrl.models.tiny import load_model
from embrl.rollout.receiver import SleepState, WeightReceiver
from embrl.rollout.sampler import sample_requests
from embrl.samples import Group, PromptRequest, Sample, SamplingParams, sampling_seed, tensor_checksum


def prompt_inputs(proc, message: str) -> Dict[str, Any]:
    """Chat template + (VL) image processing for one prompt: input_ids [1, L], and pixel_values/grid for VL."""
    msgs = json.loads(message)
    tok = tokenizer_of(proc)
    images = [c["image"] for m in msgs if isinstance(m.get("content"), list) for c in m["content"] if isinstance(c, dict) and c.get("type") == "image"]
    if images and not isinstance(proc, VLProcessor):
        raise ValueError("a text-only model was given a prompt with images; use a VL model or drop the images")
    text = chat_text(proc, msgs)
    if isinstance(proc, VLProcessor):
        return proc(text, images or None)
    ids = tok(text, add_special_tokens=False, return_tensors="pt")
    return {"input_ids": ids["input_ids"], "attention_mask": ids["attention_mask"]}


class HFBackend(WeightReceiver, SleepState):
    def __init__(self, model_path: str, model_cfg: Any, device: str = "cpu", share_prompt: bool = True):
        self.model = load_model(model_path, model_cfg.dtype, model_cfg.attn_implementation).to(device).eval()
        self.share_prompt = share_prompt
        self.proc = load_processor(model_path, model_cfg)
        self.tok = tokenizer_of(self.proc)
        self.device = device
        if not isinstance(self.proc, VLProcessor):
            use_cpu_gqa_sdpa(self.model)  # the decode batches are left-padded: masked attention without copying K/V per head
        self.version = 0
        # sampling uses exactly the configured parameters: a checkpoint's generation_config (Qwen instruct ones carry a
        # repetition_penalty, top_k, ...) would otherwise shape a distribution the learner never models
        from transformers import GenerationConfig

        gc = self.model.generation_config
        self.model.generation_config = GenerationConfig(bos_token_id=gc.bos_token_id, eos_token_id=gc.eos_token_id,
                                                        pad_token_id=gc.pad_token_id if gc.pad_token_id is not None else self.tok.pad_token_id)
        self.eos = [self.model.generation_config.eos_token_id] if isinstance(self.model.generation_config.eos_token_id, int) else list(self.model.generation_config.eos_token_id or [])
        self._guided = None
        # never sampled: a vision placeholder in a response would be counted as an image by the learner's processor
        self.banned = vision_token_ids(self.tok)

    def _processors(self, params: SamplingParams) -> Dict[str, Any]:
        if params.json_schema is None:
            return {}
        if self._guided is None:
            from embrl.rollout.guided_json import GuidedJSON

            self._guided = GuidedJSON(self.tok, self.model.config.get_text_config().vocab_size, self.eos)
        return {"logits_processor": [self._guided.processor(params.json_schema)]}

    @torch.no_grad()
    def generate(self, requests: List[PromptRequest], params: SamplingParams, engine_id: int) -> List[Group]:
        self._check_awake()
        text = not isinstance(self.proc, VLProcessor)
        if params.temperature == 0 and text and len(requests) > 1 and all(r.prompt_ids is None for r in requests):
            return self._generate_greedy_batch(requests, params, engine_id)
        if params.temperature > 0 and text and params.json_schema is None and requests:
            return self._sample_batch(requests, params, engine_id)
        # one request at a time: images (VL) and guided decoding (a logits processor keeps per-row parser state)
        groups = []
        for req in requests:
            if req.prompt_ids is not None:  # an online turn: its exact token context (text only)
                ids = torch.tensor([req.prompt_ids], dtype=torch.long)
                inputs = {"input_ids": ids.to(self.device), "attention_mask": torch.ones_like(ids).to(self.device)}
            else:
                inputs = {k: v.to(self.device) for k, v in prompt_inputs(self.proc, req.message).items()}
            torch.manual_seed(sampling_seed(req))  # the request's seed alone decides its samples
            sample = params.temperature > 0
            n = req.n if sample else 1  # greedy: one decode, copied to the group's n samples below
            if self.share_prompt and n > 1 and "pixel_values" not in inputs and inputs["input_ids"].shape[1] > 1:
                # the group's samples share the prompt: prefill it once and start every sample from its KV cache
                # (generate would otherwise expand the prompt n times before the prefill)
                ids = inputs["input_ids"]
                cache = self.model(input_ids=ids[:, :-1], use_cache=True, logits_to_keep=1).past_key_values
                cache.batch_repeat_interleave(n)
                inputs = {"input_ids": ids.repeat(n, 1), "attention_mask": inputs["attention_mask"].repeat(n, 1), "past_key_values": cache}
                n = 1
            out = self.model.generate(
                **inputs, do_sample=sample, temperature=params.temperature if sample else None, top_p=params.top_p if sample else None,
                top_k=(params.top_k if params.top_k > 0 else 0) if sample else None, max_new_tokens=params.max_new_tokens,
                num_return_sequences=n, return_dict_in_generate=True, output_scores=True,
                pad_token_id=self.tok.pad_token_id, eos_token_id=self.eos, suppress_tokens=self.banned or None, **self._processors(params),
            )
            plen = inputs["input_ids"].shape[1]
            seqs = out.sequences[:, plen:]
            # out.scores are the processed (temperature-scaled) logits the tokens were drawn from
            logps = torch.stack([torch.log_softmax(s.float(), -1) for s in out.scores], 1) if out.scores else None
            prompt_ids = inputs["input_ids"][0].tolist()
            samples = [self._decode(req, prompt_ids, seqs[i if sample else 0], (logps[i if sample else 0]) if logps is not None else None,
                                    engine_id, req.start + i) for i in range(req.n)]
            groups.append(Group(req.key, req.uid, samples))
        return groups

    def _decode(self, req: PromptRequest, prompt_ids: List[int], seq: torch.Tensor, lp_rows, engine_id: int, index: int) -> Sample:
        ids = seq.tolist()
        length, finish = len(ids), "length"
        for j, t in enumerate(ids):
            if t in self.eos:
                length, finish = j + 1, "stop"
                break
        lp = lp_rows[torch.arange(length), seq[:length]].tolist() if lp_rows is not None else []
        return self._sample(req, index, prompt_ids, ids[:length], lp, finish, engine_id)

    def _sample(self, req: PromptRequest, index: int, prompt_ids: List[int], ids: List[int], lp: List[float], finish: str,
                engine_id: int) -> Sample:
        return Sample(req.key, req.uid, index, prompt_ids, ids, self.tok.decode(ids, skip_special_tokens=True), lp, self.version, engine_id,
                      list(req.label), req.images, finish)

    def _sample_batch(self, requests: List[PromptRequest], params: SamplingParams, engine_id: int) -> List[Group]:
        """Every text request of the call in one decode loop (embrl/rollout/sampler.py), each drawing from its own seed."""
        prompts = [list(r.prompt_ids) if r.prompt_ids is not None else prompt_inputs(self.proc, r.message)["input_ids"][0].tolist()
                   for r in requests]
        drawn = sample_requests(self.model, prompts, [r.n for r in requests], [sampling_seed(r) for r in requests], params.temperature,
                                params.top_p, params.top_k, params.max_new_tokens, self.eos, self.tok.pad_token_id, self.share_prompt,
                                self.device, banned=self.banned)
        return [Group(r.key, r.uid, [self._sample(r, r.start + i, p, d.ids, d.logprobs, d.finish, engine_id) for i, d in enumerate(ds)])
                for r, p, ds in zip(requests, prompts, drawn)]

    def _generate_greedy_batch(self, requests: List[PromptRequest], params: SamplingParams, engine_id: int) -> List[Group]:
        """Greedy text prompts in one left-padded batch (evaluation: many episodes plan at once)."""
        enc = [prompt_inputs(self.proc, r.message)["input_ids"][0] for r in requests]
        L = max(len(e) for e in enc)
        pad = self.tok.pad_token_id
        ids = torch.full((len(enc), L), pad, dtype=torch.long)
        att = torch.zeros((len(enc), L), dtype=torch.long)
        for i, e in enumerate(enc):
            ids[i, L - len(e):] = e
            att[i, L - len(e):] = 1
        # a static cache: the dynamic one concatenates every layer's keys and values at every step, which was 39% of an
        # evaluation's time at 60 prompts of ~3,000 tokens (`make bench`, section eval_cache); same tokens. No
        # compile: every call has its own batch and length, and each would recompile
        out = self.model.generate(input_ids=ids.to(self.device), attention_mask=att.to(self.device), do_sample=False,
                                  max_new_tokens=params.max_new_tokens, pad_token_id=pad, eos_token_id=self.eos,
                                  cache_implementation="static", disable_compile=True, suppress_tokens=self.banned or None,
                                  **self._processors(params))
        groups = []
        for i, r in enumerate(requests):
            groups.append(Group(r.key, r.uid, [self._decode(r, enc[i].tolist(), out[i, L:], None, engine_id, r.start + j) for j in range(r.n)]))
        return groups

    def _load_named(self, named: List[tuple]) -> None:
        own = dict(self.model.named_parameters())
        unknown = [k for k, _ in named if k not in own]
        if unknown:
            raise KeyError(f"weight update names parameters the engine does not have: {unknown[:5]}")
        with torch.no_grad():
            for name, value in named:
                own[name].copy_(value.to(device=own[name].device, dtype=own[name].dtype))

    def _held(self, names: List[str]) -> Dict[str, torch.Tensor]:
        own = dict(self.model.named_parameters())
        return {n: own[n] for n in names}

    def _offload(self, tags, to_host: bool) -> None:
        if "weights" in tags and self.device.startswith("cuda"):
            self.model.to("cpu" if to_host else self.device)
            torch.cuda.empty_cache()

    def weights_checksum(self) -> str:
        return tensor_checksum({n: p for n, p in self.model.named_parameters()})
