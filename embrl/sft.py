"""`embrl sft`: supervised fine-tuning on sharegpt rows (paper Table 3) with the RFT learner's code path for the
model, freezing, DeepSpeed and checkpoints; the output directory is an HF checkpoint `embrl train` starts from."""

from __future__ import annotations

import copy
import os
import random
import time
from typing import Any, Callable, Dict, List, Optional, Tuple

from tqdm import tqdm

from embrl import checkpoint as ckpt
from embrl.data.sft_rows import encode_row, label_tokens, read_sharegpt
from embrl.errors import InputError
from embrl.learner.batching import micro_batches
from embrl.memory import trim_heap
from embrl.metrics import MetricsLogger
from embrl.safe_io import OutputLock, staged_dir, warn


def learner_ranks(cfg: Any) -> int:
    """SFT trains on the learner's ranks, as RFT does: learner.num_nodes x learner.num_gpus_per_node."""
    return cfg.learner.num_nodes * cfg.learner.num_gpus_per_node


def _learner_cfg(cfg: Any, world: int = 1) -> Any:
    """The RFT learner's knobs set from the sft.* keys. An optimizer step takes per_device_batch_size x
    grad_accum_steps rows on every rank (LLaMA-Factory's and DeepSpeed's effective batch)."""
    s = cfg.sft
    c = copy.deepcopy(cfg)
    c.learner.learning_rate = s.learning_rate
    c.learner.lr_scheduler = s.lr_scheduler
    c.learner.lr_warmup_ratio = s.warmup_ratio
    c.learner.zero_stage = s.zero_stage
    c.learner.bf16 = s.bf16
    c.model.freeze_visual_encoder = s.freeze_vision_tower
    c.model.freeze_projector = s.freeze_multi_modal_projector
    c.rft.micro_train_batch_size = s.per_device_batch_size
    c.rft.train_batch_size = s.per_device_batch_size * s.grad_accum_steps * world
    c.model.image_max_pixels = min(c.model.image_max_pixels, s.image_max_pixels)
    return c


class LocalSFT:
    """The SFT trainer of one rank in this process (`learner.num_gpus_per_node` 1 on one node). The same calls on N
    ranks: actors/sft_group.py (the CLI picks it for more than one rank)."""

    world_size = 1

    def __init__(self, model_path: str, lcfg: Any, total: int, freeze_language: bool, device: str):
        from embrl.learner.policy import PolicyLearner

        self.learner = PolicyLearner(model_path, lcfg, total_steps=total, device=device, freeze_language=freeze_language)

    @property
    def step(self) -> int:
        return self.learner.step

    def sft_round(self, micros: List[List[List[Any]]], total: int, num_micro: int, lent: List[bool]) -> Dict[str, float]:
        return self.learner.sft_round(micros[0], total, num_micro, lent[0])

    def eval_loss(self, examples: List[Any], micro_batch_size: int) -> float:
        return self.learner.sft_eval_loss(examples, micro_batch_size)

    def save_model(self, out_dir: str, model_path: str) -> None:
        self.learner.save_model(out_dir, model_path)

    def save_checkpoint(self, out_dir: str, model_path: str) -> None:
        self.learner.save_model(os.path.join(out_dir, "model"), model_path)
        self.learner.save_state(out_dir)  # its step counts SFT rounds: the resume point

    def load_state(self, ckpt_dir: str) -> None:
        self.learner.load_state(ckpt_dir)

    def parameter_counts(self) -> Tuple[int, int]:
        return self.learner.parameter_counts()

    def close(self) -> None:
        del self.learner
        trim_heap()  # a caller that trains or serves next in this process gets the activations' memory back


def split_window(window: List[Any], world: int) -> List[Tuple[List[Any], bool]]:
    """An optimizer step's rows over the ranks, contiguous shares (a grouped window's clusters stay on one rank where
    they can), the first ranks one row more when they do not divide; a rank left without a row is lent the window's
    first and trains it with weight 0 (ZeRO-3's forwards are collective)."""
    base, extra = divmod(len(window), world)
    out, i = [], 0
    for r in range(world):
        k = base + (r < extra)
        share = window[i: i + k]
        i += k
        out.append((share, False) if share else ([window[0]], True))
    return out


def combine_sft(results: List[Dict[str, float]], total: int) -> Dict[str, float]:
    """The ranks' sft_round results as one step's: the loss over every rank's tokens; grad norm and lr are the
    group's (rank 0's); the step took as long as its slowest rank."""
    out = dict(results[0])
    out["loss_sum"] = sum(r["loss_sum"] for r in results)
    out["loss"] = out["loss_sum"] / max(total, 1)
    out["tokens"] = sum(r["tokens"] for r in results)
    out["seconds"] = max(r["seconds"] for r in results)
    return out


def _save(trainer: Any, model_path: str, root: str, step: int, max_keep: int) -> str:
    """Model (HF), optimizer, schedule and step under a temporary name, renamed when complete."""
    tmp = ckpt.tmp_dir(root, step)
    trainer.save_checkpoint(tmp, model_path)
    final = ckpt.finalize(tmp, root, step, {"step": step})
    ckpt.prune(root, max_keep)
    return final


def cut_user_turns(row: dict, marker: str) -> dict:
    """The row with each user turn starting at `marker` (its image markers kept): a short-context warm-up that
    teaches a model from scratch to read the instruction and history before it meets the ~2,300-token prompt."""
    from embrl.data.sft_rows import IMAGE_MARKER

    msgs = []
    for m in row["messages"]:
        text = str(m.get("content", ""))
        if m.get("role") == "user" and marker in text:
            text = IMAGE_MARKER * text.count(IMAGE_MARKER) + text[text.index(marker):]
        msgs.append({**m, "content": text})
    return {**row, "messages": msgs}


def _prompt_of(ex: Any) -> tuple:
    from embrl.data.sft_rows import IGNORE

    first = next((i for i, x in enumerate(ex.labels) if x != IGNORE), len(ex.labels))
    return tuple(ex.input_ids[:first])


def _joins(head: tuple, prompt: tuple) -> bool:
    """A row runs in its cluster's micro-batch when it shares at least half of its prompt with the cluster's first
    row: one trajectory's first plan, replan and step rows share ~1,600 of ~1,700 tokens, rows of other scenes only the
    rules (~400), and batching those pays their padded activations (4 such rows OOMed at 24 GB) for no shared work."""
    return 2 * len(os.path.commonprefix([head, prompt])) >= len(prompt)


def _runs(items: List[Any], prompt_of: Callable[[Any], tuple], cap: Optional[int] = None) -> List[List[Any]]:
    """Consecutive items (sorted by prompt) cut into runs that share most of their prompt (`_joins`), at most `cap` long."""
    out: List[List[Any]] = []
    head: tuple = ()
    for it in items:
        p = prompt_of(it)
        if out and (cap is None or len(out[-1]) < cap) and _joins(head, p):
            out[-1].append(it)
        else:
            out.append([it])
            head = p
    return out


def epoch_batches(train_set: List[Any], per_step: int, rng: random.Random, group_by_prompt: bool) -> List[List[int]]:
    """One epoch's optimizer-step windows. With group_by_prompt the rows are sorted by prompt and cut into clusters
    that share most of their prompt (a trajectory's rows, a scene's); the clusters, shuffled, are packed whole into
    windows of up to per_step rows (one larger than per_step is cut), so the learner runs each cluster's prefix once
    (`prefix_micro_batches`) and the packing changes from epoch to epoch."""
    order = list(range(len(train_set)))
    rng.shuffle(order)  # replayed from the seed on resume, so the data order continues where it stopped
    if not group_by_prompt:
        return [order[i: i + per_step] for i in range(0, len(order), per_step)]
    order.sort(key=lambda i: _prompt_of(train_set[i]))  # stable: equal prompts keep the shuffled order
    clusters = _runs(order, lambda i: _prompt_of(train_set[i]))
    chunks = [c[i: i + per_step] for c in clusters for i in range(0, len(c), per_step)]
    rng.shuffle(chunks)
    windows: List[List[int]] = []
    for c in chunks:
        if windows and len(windows[-1]) + len(c) <= per_step:
            windows[-1].extend(c)
        else:
            windows.append(list(c))
    return windows


def prefix_micro_batches(window: List[Any], size: int) -> List[List[Any]]:
    """A grouped window's micro-batches: consecutive rows of one cluster, at most `size`; a micro-batch never mixes
    rows that part early in their prompt (the learner's shared prefix would be short and the padding long)."""
    return _runs(window, _prompt_of, cap=size)


def steps_per_epoch(train_set: List[Any], per_step: int, group_by_prompt: bool) -> int:
    """Grouped windows hold whole clusters, so an epoch may take more than len / per_step steps; packing depends on
    the shuffle, and the schedule's length is the count for one seeded draw."""
    return len(epoch_batches(train_set, per_step, random.Random(0), group_by_prompt))


def split_eval(examples: List[Any], fraction: float, rng: random.Random) -> Tuple[List[Any], List[Any]]:
    """The held-out rows and the training rows, shuffled. Identical rows (two trajectories with the same prompt and plan)
    fall on one side, so the eval loss is never measured on a row that also trains; without copies the draw is a plain
    shuffle of the rows (same permutation, same split)."""
    same: Dict[tuple, List[Any]] = {}
    for ex in examples:
        same.setdefault((tuple(ex.input_ids), tuple(ex.labels)), []).append(ex)
    groups = list(same.values())
    rng.shuffle(groups)
    n_eval, eval_set = int(len(examples) * fraction), []
    while groups and len(eval_set) < n_eval:
        eval_set += groups.pop(0)
    return eval_set, [ex for g in groups for ex in g]


def _warn_rows(errors: List[str], shown: int = 20) -> None:
    for e in errors[:shown]:
        warn(f"skipped {e}")
    if len(errors) > shown:
        warn(f"skipped {len(errors) - shown} more bad rows")


TrainerFactory = Callable[[str, Any, int, bool], Any]


def run_sft(cfg: Any, progress: bool = True, make_trainer: Optional[TrainerFactory] = None) -> Dict[str, Any]:
    """make_trainer(model_path, learner cfg, total steps, freeze_language) -> a trainer with LocalSFT's calls; None:
    LocalSFT, which trains one rank (a config of more ranks needs the Ray group: `embrl sft` passes it)."""
    lock = OutputLock(cfg.sft.output_dir, "sft.output_dir").acquire()  # before anything loads: a busy or read-only directory fails now
    try:
        return _run_sft(cfg, progress, make_trainer)
    finally:
        lock.release()


def _run_sft(cfg: Any, progress: bool, make_trainer: Optional[TrainerFactory]) -> Dict[str, Any]:
    from embrl.models.processor import load_processor
    from embrl.models.tiny import ensure_model

    s = cfg.sft
    rows, errors = read_sharegpt(s.dataset)  # before the model loads: a file of bad rows stops at once
    _warn_rows(errors)
    if not rows:
        raise InputError(f"no usable SFT row in {s.dataset}: {len(errors)} bad rows (see the warnings)")
    model_path = ensure_model(cfg)
    if s.max_samples:
        rows = rows[: s.max_samples]
    if s.user_from:
        rows = [cut_user_turns(r, s.user_from) for r in rows]
    proc = load_processor(model_path, cfg.model)
    examples, dropped, refused = [], 0, []
    for row in rows:
        try:
            ex = encode_row(row, proc, s.cutoff_len, s.overlong)
        except InputError as e:  # an image that does not open, a literal special token: this row only
            refused.append(str(e))
            continue
        if ex is None:
            dropped += 1
        else:
            examples.append(ex)
    _warn_rows(refused)
    errors += refused
    if not examples:
        raise InputError(f"no SFT example left from {s.dataset}: {len(errors)} bad rows (see the warnings), "
                         f"{dropped} dropped for 'sft.cutoff_len'={s.cutoff_len}")
    rng = random.Random(s.seed)
    eval_set, train_set = split_eval(examples, s.eval_fraction, rng)
    world = learner_ranks(cfg) if make_trainer is not None else 1
    if make_trainer is None and learner_ranks(cfg) > 1:
        raise ValueError(f"{learner_ranks(cfg)} learner ranks ('learner.num_nodes' x 'learner.num_gpus_per_node') need the "
                         "Ray learner group: run `embrl sft`, or pass make_trainer")
    per_step = s.per_device_batch_size * s.grad_accum_steps * world
    total = max(1, int(steps_per_epoch(train_set, per_step, s.group_by_prompt) * s.num_train_epochs))
    lcfg = _learner_cfg(cfg, world)
    if lcfg.learner.lora_rank > 0:
        from embrl.config import check_lora_zero

        check_lora_zero(lcfg.learner.backend, lcfg.learner.zero_stage, "sft.zero_stage")
    device = "cuda" if cfg.resources.use_gpu else "cpu"
    if make_trainer is None:
        trainer = LocalSFT(model_path, lcfg, total, s.freeze_language_model, device)
    else:
        trainer = make_trainer(model_path, lcfg, total, s.freeze_language_model)
    try:
        return _train(cfg, trainer, model_path, train_set, eval_set, total, per_step, rng, progress, dropped, errors)
    finally:
        trainer.close()


def _train(cfg: Any, trainer: Any, model_path: str, train_set: List[Any], eval_set: List[Any], total: int, per_step: int,
           rng: random.Random, progress: bool, dropped: int, errors: List[str]) -> Dict[str, Any]:
    s = cfg.sft
    first_eval = trainer.eval_loss(eval_set, s.per_device_batch_size) if eval_set else None
    ckpt_root = os.path.join(s.output_dir, "checkpoints")
    resume_from = ckpt.resolve_resume(s.resume, ckpt_root, "sft.resume", warn=warn)
    if resume_from:
        trainer.load_state(resume_from)
    done = trainer.step
    logger = MetricsLogger(s.output_dir, cfg.logging.tensorboard, cfg.logging.jsonl, purge_step=done + 1 if resume_from else None)
    history, t0 = [], time.time()
    bar = tqdm(total=total, initial=done, desc="sft", disable=not (progress and cfg.logging.progress_bar), unit="step")
    step = 0
    while step < total:
        for idx in epoch_batches(train_set, per_step, rng, s.group_by_prompt):
            if step >= total:
                break
            if step < done:
                step += 1
                continue
            window = [train_set[j] for j in idx]
            shares = split_window(window, trainer.world_size)
            micros = [prefix_micro_batches(share, s.per_device_batch_size) if s.group_by_prompt
                      else micro_batches(share, s.per_device_batch_size) for share, _ in shares]
            st = trainer.sft_round(micros, label_tokens(window), max(len(m) for m in micros), [lent for _, lent in shares])
            step += 1
            st["tokens_per_s"] = st["tokens"] / st["seconds"] if st["seconds"] else 0.0
            logger.log(step, {f"sft/{k}": v for k, v in st.items()})
            history.append(st)
            bar.update(1)
            bar.set_postfix(loss=f"{st['loss']:.3f}")
            if s.save_steps and step % s.save_steps == 0 and step < total:
                _save(trainer, model_path, ckpt_root, step, s.max_keep)
    bar.close()
    final_eval = trainer.eval_loss(eval_set, s.per_device_batch_size) if eval_set else None
    if final_eval is not None:
        logger.log(step, {"sft/eval_loss": final_eval})
    logger.close()
    out = os.path.join(s.output_dir, "model")
    with staged_dir(out) as tmp:  # a run stopped while saving leaves the previous model whole, never half of each
        trainer.save_model(tmp, model_path)
    trainable, frozen = trainer.parameter_counts()
    return {"ranks": trainer.world_size, "model": out, "steps": step, "examples": len(train_set), "eval_examples": len(eval_set), "dropped_for_length": dropped,
            "bad_rows": len(errors), "resumed_from": resume_from, "losses": [h["loss"] for h in history],
            "first_loss": history[0]["loss"] if history else None, "last_loss": history[-1]["loss"] if history else None,
            "eval_loss_before": first_eval, "eval_loss_after": final_eval, "seconds": time.time() - t0,
            "frozen_parameters": frozen, "trainable_parameters": trainable}
