"""The GRPO learner on one rank: log-prob passes, the clipped policy loss over micro-batches with gradient
accumulation, gradient clipping, optimizer + LR schedule; plain torch (gradients all-reduced over gloo/NCCL
when several ranks) or DeepSpeed ZeRO-2/3. Also the frozen reference model (log-probs only)."""

from __future__ import annotations

import os
import time
from typing import Any, Dict, List, Optional, Sequence, Tuple

import torch

from embrl.learner.batching import (
    collate,
    drop_right_padding_mask,
    micro_batches,
    response_logps,
    response_start,
    to_padded,
)
from embrl.learner.freeze import apply_freezing, find_vision_modules
from embrl.learner.prefix import forward_logits
from embrl.learner.stats import add as add_stats
from embrl.loss import entropy_from_logits, policy_loss, tis_weights, token_logprobs
from embrl.models.processor import load_processor, tokenizer_of, vision_token_ids
from embrl.models.tiny import load_model
from embrl.samples import Sample, sorted_checksum, tensor_checksum


def _dist():
    import torch.distributed as dist

    return dist if dist.is_available() and dist.is_initialized() else None


class LogProbModel:
    """A model that only scores: the reference (frozen initial policy)."""

    def __init__(self, model_path: str, model_cfg: Any, temperature: float, device: str = "cpu", share_prefix: bool = True):
        self.model = load_model(model_path, model_cfg.dtype, model_cfg.attn_implementation).to(device).eval()
        self.share_prefix = share_prefix
        for p in self.model.parameters():
            p.requires_grad_(False)
        self.proc = load_processor(model_path, model_cfg)
        self.pad_id = tokenizer_of(self.proc).pad_token_id
        self.banned = vision_token_ids(self.proc)  # read as text, out of the distribution: the engines never sample them
        self.temperature = temperature if temperature > 0 else 1.0
        self.device = device

    def _banned_t(self) -> Optional[torch.Tensor]:
        return torch.tensor(self.banned, dtype=torch.long, device=self.device) if self.banned else None

    @torch.no_grad()
    def logprobs(self, samples: Sequence[Sample], micro_batch_size: int) -> List[List[float]]:
        out: List[List[float]] = []
        for mb in micro_batches(list(samples), micro_batch_size):
            batch, start = collate(mb, self.proc, self.pad_id, banned=self.banned), response_start(mb)
            logits = forward_logits(self.model, batch, self.device, start, self.share_prefix)
            lp = token_logprobs(logits, batch["input_ids"][:, start + 1:].to(self.device), self.temperature, self._banned_t())
            out += response_logps(lp.cpu(), batch, mb, start)
        return out


def deepspeed_config(cfg: Any, world_size: int, cuda: bool) -> Dict[str, Any]:
    """The DeepSpeed config of a learner rank. Under bf16 the gradients accumulate in fp32 (`data_types`): summed in
    bf16 over the paper's 16 micro-batches a step, each addition keeps 8 bits of mantissa."""
    ln, r = cfg.learner, cfg.rft
    bf16 = bool(ln.bf16 and cuda)
    ds = {
        "train_micro_batch_size_per_gpu": r.micro_train_batch_size,
        # nominal only: the round's last micro-batch is marked as the boundary (see _backward)
        "gradient_accumulation_steps": max(1, r.train_batch_size // (r.micro_train_batch_size * world_size)),
        "gradient_clipping": ln.max_norm,
        "zero_optimization": {"stage": ln.zero_stage, "offload_optimizer": {"device": "cpu"} if ln.adam_offload else {"device": "none"}},
        "bf16": {"enabled": bf16},
        "steps_per_print": 10**9,
        "wall_clock_breakdown": False,
    }
    if bf16:
        ds["data_types"] = {"grad_accum_dtype": "fp32"}
    return ds


class PolicyLearner(LogProbModel):
    def __init__(self, model_path: str, cfg: Any, rank: int = 0, world_size: int = 1, total_steps: int = 1000, device: str = "cpu",
                 freeze_language: bool = False):
        from transformers import get_scheduler

        self.cfg = cfg
        self.rank, self.world_size = rank, world_size
        self.model = load_model(model_path, cfg.model.dtype, cfg.model.attn_implementation).to(device)
        self.model.train()
        if cfg.model.gradient_checkpointing:
            self.model.gradient_checkpointing_enable()
        self.frozen = apply_freezing(self.model, cfg.model.freeze_visual_encoder, cfg.model.freeze_projector, freeze_language)
        self.lora = cfg.learner.lora_rank > 0
        if self.lora:
            self._apply_lora(cfg)
        self.proc = load_processor(model_path, cfg.model)
        self.pad_id = tokenizer_of(self.proc).pad_token_id
        self.banned = vision_token_ids(self.proc)
        self.temperature = cfg.rollout.temperature if cfg.rollout.temperature > 0 else 1.0
        self.device = device
        # gradient checkpointing turns the KV cache off in training, and the shared prefix lives in it
        self.share_prefix = cfg.learner.share_prefix and not cfg.model.gradient_checkpointing
        ln = cfg.learner
        params = [p for p in self.model.parameters() if p.requires_grad]
        self.optimizer = torch.optim.AdamW(params, lr=ln.learning_rate, betas=tuple(ln.adam_betas), weight_decay=ln.weight_decay)
        self._warmup = int(ln.lr_warmup_ratio * total_steps) if ln.lr_scheduler != "constant" else 0
        self._total_steps = total_steps
        self.scheduler = get_scheduler(ln.lr_scheduler, self.optimizer, num_warmup_steps=self._warmup, num_training_steps=total_steps)
        self.engine = None
        if ln.backend == "deepspeed":
            self._init_deepspeed()
        # ZeRO-3 on several ranks: every forward gathers each module's parameters collectively, so all ranks must run
        # the same modules in the same order. The shared-prefix pass runs the model twice where another rank may run
        # it once, and only a rank whose micro-batch has images runs the vision tower: see _forward
        self._zero3_group = self.engine is not None and ln.zero_stage == 3 and world_size > 1
        if self._zero3_group:
            self.share_prefix = False
        self._tower = find_vision_modules(self.model)[0] if self._zero3_group else None
        self.step = 0

    def _apply_lora(self, cfg: Any) -> None:
        """Adapters on the language model's target modules; a frozen vision tower gets none (it stays frozen)."""
        from embrl.learner.freeze import find_vision_modules
        from embrl.learner.lora import apply_lora

        ln = cfg.learner
        tower, _ = find_vision_modules(self.model)
        exclude = []
        if tower is not None and cfg.model.freeze_visual_encoder:
            tower_ids = {id(m) for m in tower.modules()}
            exclude = [n for n, m in self.model.named_modules() if id(m) in tower_ids and n]
        self.lora_modules = apply_lora(self.model, ln.lora_rank, ln.lora_alpha, ln.lora_dropout, ln.lora_target_modules, exclude,
                                       ln.lora_layers)
        if cfg.model.gradient_checkpointing:
            # with the embeddings frozen, checkpointed blocks would see inputs without grad and return none
            self.model.enable_input_require_grads()
        self.frozen = [n for n, p in self.model.named_parameters() if not p.requires_grad]

    # ------------------------------------------------------------------ deepspeed
    def _init_deepspeed(self) -> None:
        import deepspeed

        ln = self.cfg.learner
        ds_config = deepspeed_config(self.cfg, self.world_size, torch.cuda.is_available())
        if ln.adam_offload:
            # ZeRO-Offload steps the optimizer on the host: DeepSpeed's CPU Adam (a client torch AdamW is refused)
            from deepspeed.ops.adam import DeepSpeedCPUAdam
            from transformers import get_scheduler

            params = [p for p in self.model.parameters() if p.requires_grad]
            self.optimizer = DeepSpeedCPUAdam(params, lr=ln.learning_rate, betas=tuple(ln.adam_betas), weight_decay=ln.weight_decay,
                                              adamw_mode=True)
            self.scheduler = get_scheduler(ln.lr_scheduler, self.optimizer, num_warmup_steps=self._warmup,
                                           num_training_steps=self._total_steps)
        if _dist() is None and "RANK" not in os.environ:
            # one process outside torchrun/Ray (`embrl sft`): a group of one on loopback instead of DeepSpeed's MPI discovery
            import socket

            with socket.socket() as sock:
                sock.bind(("127.0.0.1", 0))
                port = sock.getsockname()[1]
            os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), RANK="0", WORLD_SIZE="1", LOCAL_RANK="0")
        self.engine, self.optimizer, _, self.scheduler = deepspeed.initialize(
            model=self.model, optimizer=self.optimizer, lr_scheduler=self.scheduler, config=ds_config, dist_init_required=_dist() is None
        )
        self.model = self.engine.module

    # ------------------------------------------------------------------ training
    def _module(self):
        return self.engine if self.engine is not None else self.model

    @torch.no_grad()
    def logprobs(self, samples: Sequence[Sample], micro_batch_size: int, num_micro_global: Optional[int] = None) -> List[List[float]]:
        """Old log-probs of this rank's shard; under ZeRO-3 a rank with fewer micro-batches repeats its last one
        (result discarded) until every rank ran `num_micro_global` forwards, since each forward gathers collectively."""
        was = self.model.training
        self.model.eval()
        try:
            out: List[List[float]] = []
            mbs = micro_batches(list(samples), micro_batch_size)
            for j in range(max(len(mbs), num_micro_global or 0)):
                mb = mbs[min(j, len(mbs) - 1)]
                batch, start = collate(mb, self.proc, self.pad_id, banned=self.banned), response_start(mb)
                logits = self._forward(batch, start)
                if j < len(mbs):
                    lp = token_logprobs(logits, batch["input_ids"][:, start + 1:].to(self.device), self.temperature, self._banned_t())
                    out += response_logps(lp.cpu(), batch, mb, start)
            return out
        finally:
            self.model.train(was)

    def train_round(self, samples: Sequence[Sample], old_logps: Optional[Sequence[Sequence[float]]], ref_logps: Optional[Sequence[Sequence[float]]],
                    num_seqs_global: int, num_tokens_global: int, num_micro_global: Optional[int] = None,
                    weightless: bool = False) -> Dict[str, Any]:
        """One optimizer step per epoch over this rank's shard of the round (GRPO, eq. 11 with eq. 6's reward).

        `old_logps` None (one epoch only): every micro-batch of the epoch runs before its optimizer step, so the
        policy that scores it is the one a separate old-log-prob pass would have run; its detached log-probs are the
        old ones (ratio 1, the same gradient) and come back per sample under "old_logps", one forward saved.

        Returns additive sums (embrl/learner/stats.py) so the group can combine ranks exactly. `num_micro_global`
        is the most micro-batches any rank has: under ZeRO-3 every forward gathers parameters collectively, so a
        rank with fewer runs weightless repeats of its own micro-batches until all ranks ran the same number, and a
        `weightless` rank (fewer samples than ranks: it was lent one) only joins the collectives."""
        r = self.cfg.rft
        denom = (num_seqs_global if r.loss_agg == "seq-mean-token-mean" else num_tokens_global) / self.world_size
        acc: Dict[str, float] = {}
        t0 = time.time()
        idx = list(range(len(samples)))
        if r.length_grouping:  # similar lengths share a micro-batch: less padding, the same loss (global denominators)
            if self.share_prefix:  # and a group's samples stay together, so their whole prompt runs once
                idx.sort(key=lambda i: (len(samples[i].prompt_ids), samples[i].uid, len(samples[i].response_ids)))
            else:
                idx.sort(key=lambda i: len(samples[i].prompt_ids) + len(samples[i].response_ids))
        grad_norm = 0.0
        own: Optional[List[Optional[List[float]]]] = None
        if old_logps is None:
            if r.max_epochs != 1:
                raise ValueError(f"old log-probs from the training forward need one epoch; 'rft.max_epochs'={r.max_epochs} needs the "
                                 f"separate pass (rft.old_logprobs=pass)")
            own = [None] * len(samples)
        for _ in range(r.max_epochs):
            mbs = list(micro_batches(idx, r.micro_train_batch_size))
            total = max(len(mbs), num_micro_global or 0)
            for j in range(total):
                pad = weightless or j >= len(mbs)  # a repeat that only joins the collectives: its loss is multiplied by 0
                mb_idx = mbs[j % len(mbs)]
                mb = [samples[i] for i in mb_idx]
                batch, start = collate(mb, self.proc, self.pad_id, banned=self.banned), response_start(mb)
                T = batch["input_ids"].shape[1]
                logits = self._forward(batch, start)
                logp = token_logprobs(logits, batch["input_ids"][:, start + 1:].to(self.device), self.temperature, self._banned_t())
                if own is None:
                    old = to_padded([old_logps[i] for i in mb_idx], mb, T, start).to(self.device)
                else:
                    old = logp.detach()
                    if not pad:
                        for i, lp in zip(mb_idx, response_logps(old.cpu(), batch, mb, start)):
                            own[i] = lp
                ref = to_padded([ref_logps[i] for i in mb_idx], mb, T, start).to(self.device) if ref_logps is not None else None
                adv = torch.tensor([s.advantage for s in mb], dtype=torch.float32, device=self.device)
                mask = batch["response_mask"][:, start:].to(self.device)
                w = self._is_weights(mb, old, T, start) if r.importance_correction == "tis" else None
                loss, stats = policy_loss(logp, old, adv, mask, r.eps_clip_low, r.eps_clip_high, ref, r.init_kl_coef, r.kl_estimator, r.loss_agg, denom, w)
                if w is not None:
                    m = mask.bool()
                    stats["is_weight_mean"] = float(w[m].sum())
                    stats["is_capped_fraction"] = float((w[m] >= r.tis_cap).float().sum())
                stats["entropy"] = entropy_from_logits(logits.detach(), mask, reduce="sum")
                self._backward(loss * 0.0 if pad else loss, last=j == total - 1)
                if not pad:
                    add_stats(acc, stats)
            grad_norm = self._optimizer_step()
        if "policy_loss" in acc:
            acc["policy_loss"] /= r.max_epochs  # each epoch's shares add up to the loss once: report its mean over epochs
        acc["grad_norm"] = grad_norm  # the last epoch's
        acc["actor_lr"] = self.scheduler.get_last_lr()[0] if hasattr(self.scheduler, "get_last_lr") else self.cfg.learner.learning_rate
        acc["train_seconds"] = time.time() - t0
        if own is not None:
            acc["old_logps"] = own
        self.step += 1
        return acc

    def parameter_counts(self) -> Tuple[int, int]:
        """(trainable elements, frozen parameter tensors); a ZeRO-3 parameter's numel() is its empty local stand-in."""
        trainable = sum(getattr(p, "ds_numel", p.numel()) for p in self.model.parameters() if p.requires_grad)
        return trainable, len(self.frozen)

    def _forward(self, batch: Dict[str, torch.Tensor], start: int) -> torch.Tensor:
        """forward_logits, with ZeRO-3's collectives kept in step across ranks: when any rank's micro-batch has images
        (one all-reduce of a flag), a rank without runs the vision tower on a one-patch-group dummy where the image
        ranks run theirs (right after the token embedding: Qwen2.5-VL embeds the tokens, then the images), and adds
        it to the logits times 0, so that a trainable tower's backward joins too."""
        if self._tower is None:  # a text model, or nothing collective to keep in step
            return forward_logits(self._module(), batch, self.device, start, self.share_prefix)
        import torch.distributed as dist

        has = torch.tensor([1 if "pixel_values" in batch else 0], device=self.device)
        dist.all_reduce(has, op=dist.ReduceOp.MAX)
        if not int(has) or "pixel_values" in batch:
            return forward_logits(self._module(), batch, self.device, start, self.share_prefix)
        extra: List[torch.Tensor] = []
        embed = self._module().get_input_embeddings()
        handle = embed.register_forward_hook(lambda *_: extra.append(self._dummy_vision()) if not extra else None)
        try:
            logits = forward_logits(self._module(), batch, self.device, start, self.share_prefix)
        finally:
            handle.remove()
        return logits + 0.0 * extra[0] if extra else logits

    def _dummy_vision(self) -> torch.Tensor:
        tower = self._tower
        c, m = tower.config, tower.spatial_merge_size
        dim = c.in_channels * c.temporal_patch_size * c.patch_size ** 2
        pixels = torch.zeros(m * m, dim, dtype=next(tower.parameters()).dtype, device=self.device)
        out = tower(pixels, grid_thw=torch.tensor([[1, m, m]], device=self.device))
        feats = getattr(out, "pooler_output", None)
        return (feats if feats is not None else getattr(out, "last_hidden_state", out)).float().sum()

    def _backward(self, loss: torch.Tensor, last: bool) -> None:
        """One micro-batch's gradient. DeepSpeed counts accumulation itself and would step the optimizer only every
        `gradient_accumulation_steps` calls of step(); the round's last micro-batch is marked as the boundary
        instead, so exactly one optimizer step follows each round whatever its size."""
        if self.engine is not None:
            self.engine.set_gradient_accumulation_boundary(last)
            # DeepSpeed divides by its accumulation steps; our denominators already make the global mean
            self.engine.backward(loss * self.engine.gradient_accumulation_steps())
        else:
            loss.backward()

    def _is_weights(self, mb: Sequence[Sample], old: torch.Tensor, T: int, start: int) -> torch.Tensor:
        for s in mb:
            if len(s.engine_logprobs) != len(s.response_ids):
                raise ValueError(f"'rft.importance_correction'=tis needs the engine's per-token log-probs; sample {s.uid}#{s.index} "
                                 f"has {len(s.engine_logprobs)} for {len(s.response_ids)} tokens")
        behaviour = to_padded([s.engine_logprobs for s in mb], mb, T, start).to(self.device)
        return tis_weights(old, behaviour, self.cfg.rft.tis_cap)

    def sft_round(self, micro: Sequence[Sequence[Any]], total_global: Optional[int] = None, num_micro_global: Optional[int] = None,
                  weightless: bool = False) -> Dict[str, float]:
        """One optimizer step of SFT over gradient-accumulation micro-batches of SFTExamples: token-mean
        cross-entropy on assistant tokens over the whole accumulation window, of every rank (`total_global`: the
        window's label tokens on all ranks; the ranks' gradients are averaged, so each divides by its share of it).
        As in train_round, a rank with fewer micro-batches than `num_micro_global` runs weightless repeats (ZeRO-3's
        forwards are collective), and a `weightless` rank (lent a row: fewer rows than ranks) only joins them."""
        from embrl.data.sft_rows import IGNORE, label_tokens

        own = label_tokens([ex for mb in micro for ex in mb])
        total = own if total_global is None else total_global
        denom = max(total, 1) / self.world_size
        loss_sum, t0 = 0.0, time.time()
        micro = list(micro)
        n = max(len(micro), num_micro_global or 0)
        for j in range(n):
            pad = weightless or j >= len(micro)
            batch, labels, start = self._sft_batch(micro[j % len(micro)])
            logits = self._forward(batch, start)
            ce = torch.nn.functional.cross_entropy(logits.reshape(-1, logits.shape[-1]).float(), labels.reshape(-1).to(self.device),
                                                   ignore_index=IGNORE, reduction="sum")
            self._backward(ce * 0.0 if pad else ce / denom, last=j == n - 1)
            if not pad:
                loss_sum += float(ce.detach())
        grad_norm = self._optimizer_step()
        self.step += 1
        return {"loss": loss_sum / max(total, 1), "loss_sum": loss_sum, "grad_norm": grad_norm, "lr": self.scheduler.get_last_lr()[0],
                "tokens": 0 if weightless else own, "seconds": time.time() - t0}

    @torch.no_grad()
    def sft_eval_sums(self, examples: Sequence[Any], micro_batch_size: int, num_micro_global: Optional[int] = None,
                      weightless: bool = False) -> Tuple[float, int]:
        """(summed cross-entropy, label tokens) over examples; pads as sft_round does, counted nowhere."""
        from embrl.data.sft_rows import IGNORE

        was = self.model.training
        self.model.eval()
        total, n = 0.0, 0
        mbs = list(micro_batches(list(examples), micro_batch_size))
        for j in range(max(len(mbs), num_micro_global or 0)):
            batch, labels, start = self._sft_batch(mbs[j % len(mbs)])
            logits = self._forward(batch, start)
            if weightless or j >= len(mbs):
                continue
            total += float(torch.nn.functional.cross_entropy(logits.reshape(-1, logits.shape[-1]).float(), labels.reshape(-1).to(self.device),
                                                             ignore_index=IGNORE, reduction="sum"))
            n += int((labels != IGNORE).sum())
        self.model.train(was)
        return total, n

    def sft_eval_loss(self, examples: Sequence[Any], micro_batch_size: int) -> float:
        total, n = self.sft_eval_sums(examples, micro_batch_size)
        return total / max(n, 1)

    def _sft_batch(self, examples: Sequence[Any], keep_mask: bool = False):
        from embrl.data.sft_rows import IGNORE

        T = max(len(ex.input_ids) for ex in examples)
        ids = torch.full((len(examples), T), self.pad_id, dtype=torch.long)
        att = torch.zeros((len(examples), T), dtype=torch.long)
        lab = torch.full((len(examples), T), IGNORE, dtype=torch.long)
        for i, ex in enumerate(examples):
            ids[i, : len(ex.input_ids)] = torch.tensor(ex.input_ids)
            att[i, : len(ex.input_ids)] = 1
            lab[i, : len(ex.labels)] = torch.tensor(ex.labels)
        batch = {"input_ids": ids, "attention_mask": att}
        if not keep_mask:
            drop_right_padding_mask(batch)
        images = [im for ex in examples for im in ex.images]
        if images:
            batch.update(self.proc.batch_images(ids, images))
        lab = lab[:, 1:]
        # logits from the first position any label needs (position t predicts token t + 1)
        has = lab != IGNORE
        start = int(has.to(torch.int8).argmax(dim=1)[has.any(dim=1)].min()) if bool(has.any()) else 0
        return batch, lab[:, start:], start

    def _optimizer_step(self) -> float:
        if self.engine is not None:
            if not self.engine.is_gradient_accumulation_boundary():
                raise RuntimeError("DeepSpeed would skip this optimizer step: the last micro-batch was not marked as the boundary")
            self.engine.step()
            norm = self.engine.get_global_grad_norm()
            return float(norm) if norm is not None else 0.0
        dist = _dist()
        params = [p for p in self.model.parameters() if p.requires_grad]
        if dist is not None and self.world_size > 1:
            for p in params:
                if p.grad is None:
                    p.grad = torch.zeros_like(p)
                dist.all_reduce(p.grad, op=dist.ReduceOp.SUM)
                p.grad.div_(self.world_size)
        norm = torch.nn.utils.clip_grad_norm_(params, self.cfg.learner.max_norm)
        self.optimizer.step()
        self.scheduler.step()
        self.optimizer.zero_grad(set_to_none=True)
        return float(norm)

    # ------------------------------------------------------------------ weights and state
    def trainable_state(self, keep: bool = True) -> Dict[str, torch.Tensor]:
        """What the engines need after an update (`sync_params`), gathered one at a time, on CPU. With LoRA: the
        adapted weights merged (W + BA), under the plain model's names. `keep` false: this rank only takes part in
        ZeRO-3's gathers and keeps nothing (one host copy per node, not one per rank)."""
        if not keep:
            if self._zero3():
                for _ in self.sync_params():
                    pass
            return {}
        return {n: t.detach().cpu().clone() for n, t in self.sync_params()}

    def _zero3(self) -> bool:
        return self.engine is not None and self.cfg.learner.zero_stage == 3

    def _each_param(self, which: str, by_name: bool = False, only=None):
        from embrl.learner.weight_sync import gathered_params

        return gathered_params(self.model, 3 if self._zero3() else 0, only, which, by_name)

    def sync_params(self, only=None):
        """The tensors every weight-sync path sends, one at a time in a fixed order (collective under ZeRO-3: every
        rank walks the whole iterator): the trainable parameters, or with LoRA the merged adapted weights; `only`:
        just those names (one IPC bucket)."""
        if self.lora:
            from embrl.learner.lora import merged_params

            return merged_params(self.model, changed_only=True, only=only)
        return self._each_param("sync", only=only)

    def sync_meta(self):
        """`sync_params`' names, dtypes and full shapes, on any rank, without gathering or merging anything."""
        from embrl.learner.weight_sync import param_meta, select_params

        if self.lora:
            from embrl.learner.lora import merged_meta

            return merged_meta(self.model, changed_only=True)
        return param_meta(select_params(self.model, "sync"))

    def checksum(self, trainable_only: bool = False) -> str:
        """Of what the engines hold after a sync: with LoRA the merged model under the plain names (trainable_only:
        what a sync sends, the layers that train), so an hf/mock engine's checksum equals it."""
        if self.lora:  # never under ZeRO-3
            from embrl.learner.lora import merged_params

            return tensor_checksum(dict(merged_params(self.model, changed_only=trainable_only)))
        return sorted_checksum(self._each_param("sync" if trainable_only else "all", by_name=True))

    def frozen_checksum(self) -> str:
        return sorted_checksum(self._each_param("frozen", by_name=True))

    def save_model(self, out_dir: str, src_path: str) -> None:
        """HF format (transformers and vLLM load it) plus the tokenizer/processor files."""
        import shutil

        if self.lora:  # the merged model, loadable by anything that loads the base (no adapter files); never ZeRO-3
            if self.rank == 0:
                from embrl.learner.lora import merged_state

                self.model.save_pretrained(out_dir, state_dict=merged_state(self.model), safe_serialization=True)
        elif self._zero3():
            # one parameter gathered at a time into rank 0's host copy (the others only take part): never the whole
            # model on every GPU at once
            state = {n: t.detach().cpu().clone() for n, t in self._each_param("all") if self.rank == 0}
            if self.rank == 0:
                keys = set(self.model.state_dict().keys())
                state.update((n, b.detach().cpu()) for n, b in self.model.named_buffers() if n in keys)
                self.model.save_pretrained(out_dir, state_dict=state, safe_serialization=True)
        elif self.rank == 0:
            self.model.save_pretrained(out_dir, safe_serialization=True)
        if self.rank == 0:
            os.makedirs(out_dir, exist_ok=True)
        if self.rank == 0:
            for name in os.listdir(src_path):
                if name.startswith(("tokenizer", "special_tokens", "preprocessor", "chat_template", "embrl_model", "vocab", "merges")):
                    shutil.copy(os.path.join(src_path, name), os.path.join(out_dir, name))

    def save_state(self, out_dir: str) -> None:
        if self.engine is not None:
            self.engine.save_checkpoint(out_dir, tag="rank_state", client_state={"step": self.step})
            return
        # with LoRA only the adapters (the base is frozen and reloaded from model.path) plus the base's checksum, so
        # a resume onto another base fails instead of training a mismatched pair
        named = [(n, p) for n, p in self.model.named_parameters() if p.requires_grad or not self.lora]
        st = {"optimizer": self.optimizer.state_dict(), "scheduler": self.scheduler.state_dict(), "step": self.step,
              "rng": torch.get_rng_state(), "model": {n: p.detach().cpu() for n, p in named}}
        if self.lora:
            st["lora_base_checksum"] = self.frozen_checksum()
        torch.save(st, os.path.join(out_dir, f"learner_rank{self.rank}.pt"))

    def load_state(self, ckpt_dir: str) -> None:
        if self.engine is not None:
            _, client = self.engine.load_checkpoint(ckpt_dir, tag="rank_state")
            self.step = int((client or {}).get("step", 0))
            return
        path = os.path.join(ckpt_dir, f"learner_rank{self.rank}.pt")
        if not os.path.isfile(path):
            path = os.path.join(ckpt_dir, "learner_rank0.pt")  # resuming on another world size: rank 0's state
        st = torch.load(path, weights_only=True)  # tensors and plain containers only: a checkpoint runs no code
        if ("lora_base_checksum" in st) != self.lora:
            raise ValueError(f"checkpoint {ckpt_dir} was written {'with' if 'lora_base_checksum' in st else 'without'} LoRA "
                             f"but 'learner.lora_rank' is {self.cfg.learner.lora_rank}: resume with the setting it was trained with")
        if self.lora and st["lora_base_checksum"] != self.frozen_checksum():
            raise ValueError(f"checkpoint {ckpt_dir} holds LoRA adapters of another base model than 'model.path': resume "
                             "from the model it was trained on")
        own = dict(self.model.named_parameters())
        unknown = [n for n in st["model"] if n not in own]
        if unknown:
            raise ValueError(f"checkpoint {ckpt_dir} holds parameters this learner lacks ({unknown[:3]}): resume with the "
                             "model and 'learner.lora_*' settings it was trained with")
        with torch.no_grad():
            for n, v in st["model"].items():
                own[n].copy_(v)
        self.optimizer.load_state_dict(st["optimizer"])
        self.scheduler.load_state_dict(st["scheduler"])
        self.step = st["step"]
        torch.set_rng_state(st["rng"])
