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
from embrl.data.sft_rows import encode_row, read_sharegpt
from embrl.errors import InputError
from embrl.learner.batching import micro_batches
from embrl.memory import trim_heap
from embrl.metrics import MetricsLogger
from embrl.safe_io import OutputLock, staged_dir, warn


def _learner_cfg(cfg: Any) -> Any:
    """The RFT learner's knobs set from the sft.* keys."""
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
    c.rft.train_batch_size = s.per_device_batch_size * s.grad_accum_steps
    c.model.image_max_pixels = min(c.model.image_max_pixels, s.image_max_pixels)
    return c


def _save(learner: Any, model_path: str, root: str, step: int, max_keep: int) -> str:
    """Model (HF), optimizer, schedule and step under a temporary name, renamed when complete."""
    tmp = ckpt.tmp_dir(root, step)
    learner.save_model(os.path.join(tmp, "model"), model_path)
    learner.save_state(tmp)  # its step counts SFT rounds: the resume point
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


def run_sft(cfg: Any, progress: bool = True) -> Dict[str, Any]:
    lock = OutputLock(cfg.sft.output_dir, "sft.output_dir").acquire()  # before anything loads: a busy or read-only directory fails now
    try:
        return _run_sft(cfg, progress)
    finally:
        lock.release()


def _run_sft(cfg: Any, progress: bool) -> Dict[str, Any]:
    from embrl.learner.policy import PolicyLearner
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
    per_step = s.per_device_batch_size * s.grad_accum_steps
    total = max(1, int(steps_per_epoch(train_set, per_step, s.group_by_prompt) * s.num_train_epochs))
    lcfg = _learner_cfg(cfg)
    if lcfg.learner.lora_rank > 0:
        from embrl.config import check_lora_zero

        check_lora_zero(lcfg.learner.backend, lcfg.learner.zero_stage, "sft.zero_stage")
    device = "cuda" if cfg.resources.use_gpu else "cpu"
    learner = PolicyLearner(model_path, lcfg, total_steps=total, device=device, freeze_language=s.freeze_language_model)
    first_eval = learner.sft_eval_loss(eval_set, s.per_device_batch_size) if eval_set else None
    ckpt_root = os.path.join(s.output_dir, "checkpoints")
    resume_from = ckpt.resolve_resume(s.resume, ckpt_root, "sft.resume", warn=warn)
    if resume_from:
        learner.load_state(resume_from)
    done = learner.step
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
            micro = (prefix_micro_batches(window, s.per_device_batch_size) if s.group_by_prompt
                     else micro_batches(window, s.per_device_batch_size))
            st = learner.sft_round(micro)
            step += 1
            st["tokens_per_s"] = st["tokens"] / st["seconds"] if st["seconds"] else 0.0
            logger.log(step, {f"sft/{k}": v for k, v in st.items()})
            history.append(st)
            bar.update(1)
            bar.set_postfix(loss=f"{st['loss']:.3f}")
            if s.save_steps and step % s.save_steps == 0 and step < total:
                _save(learner, model_path, ckpt_root, step, s.max_keep)
    bar.close()
    final_eval = learner.sft_eval_loss(eval_set, s.per_device_batch_size) if eval_set else None
    if final_eval is not None:
        logger.log(step, {"sft/eval_loss": final_eval})
    logger.close()
    out = os.path.join(s.output_dir, "model")
    with staged_dir(out) as tmp:  # a run stopped while saving leaves the previous model whole, never half of each
        learner.save_model(tmp, model_path)
    trainable = sum(p.numel() for p in learner.model.parameters() if p.requires_grad)
    frozen = len(learner.frozen)
    del learner
    trim_heap()  # a caller that trains or serves next in this process gets the activations' memory back
    return {"model": out, "steps": step, "examples": len(train_set), "eval_examples": len(eval_set), "dropped_for_length": dropped,
            "bad_rows": len(errors), "resumed_from": resume_from, "losses": [h["loss"] for h in history],
            "first_loss": history[0]["loss"] if history else None, "last_loss": history[-1]["loss"] if history else None,
            "eval_loss_before": first_eval, "eval_loss_after": final_eval, "seconds": time.time() - t0,
            "frozen_parameters": frozen, "trainable_parameters": trainable}
