"""TRL's GRPOTrainer and embrl side by side: the same tiny model, prompts, reward, group size, batch, completion
length, learning rate and steps, on this CPU, runs alternated, medians reported, and where each step's time goes.

Two configurations: the RFT prompts as built (~2,300 tokens, a long shared prefix) and a ~110-token prompt where
nothing is shared (instruction, history and the output format only), as measured in issue 21.
"""

from __future__ import annotations

import json
import os
import statistics
import tempfile
import time
from dataclasses import dataclass
from typing import Callable, Dict, List, Optional

SHORT_PROMPT = ("You are a household robot. Plan the given task.\nInstruction: {instruction}\nDone so far: {history}\n"
                'Output the plan as JSON: {{"executable_plan": [{{"action_id": <id>, "action_name": "<action>"}}, ...]}}')

EMBRL_PHASES = ("generate", "score", "logprobs", "train", "sync", "driver")
TRL_PHASES = ("generate", "score", "prepare", "train", "other")


@dataclass
class TRLCase:
    name: str
    short: bool  # the ~110-token prompt instead of the dataset's own
    group: int
    prompts: int  # per step
    max_len: int
    steps: int
    runs: int
    micro: int  # samples: TRL's per_device_train_batch_size, embrl's rft.micro_train_batch_size
    rollout_micro: int  # prompts per embrl engine call (rollout.micro_rollout_batch_size)

    @property
    def batch(self) -> int:
        return self.group * self.prompts


def cases(smoke: bool) -> List[TRLCase]:
    if smoke:
        # the short case takes 2 steps so the async mode overlaps something, and 2 micro-batches per step
        return [TRLCase("long", False, 2, 2, 8, 1, 1, 4, 2), TRLCase("short", True, 4, 2, 16, 2, 1, 4, 2)]
    # long: the configuration of the first measurement (2 prompts per engine call); short: issue 21's (all 16 in one)
    return [TRLCase("long", False, 4, 4, 32, 4, 2, 16, 2), TRLCase("short", True, 8, 16, 64, 8, 2, 16, 16)]


def short_rows(rows: List[dict]) -> List[dict]:
    from embrl.prompts import user_message

    out = []
    for r in rows:
        text = SHORT_PROMPT.format(instruction=r["instruction"].strip(), history=", ".join(r["history"]) or "nothing yet")
        out.append({**r, "message": json.dumps(user_message(text, None))})
    return out


def _median_phases(per_run: List[Dict[str, float]]) -> Dict[str, float]:
    return {k: statistics.median(p[k] for p in per_run) for k in per_run[0]}


def _trl_run(case: TRLCase, model_dir: str, ds, reward: Callable) -> tuple:
    import torch
    from transformers import AutoModelForCausalLM, AutoTokenizer
    from trl import GRPOConfig, GRPOTrainer

    spent: Dict[str, float] = {k: 0.0 for k in ("generate", "score", "gen_total", "step")}

    def timed(key: str, fn: Callable) -> Callable:
        def wrapper(*a, **kw):
            t = time.perf_counter()
            try:
                return fn(*a, **kw)
            finally:
                spent[key] += time.perf_counter() - t
        return wrapper

    class TimedGRPO(GRPOTrainer):
        # TRL's own phases: generation, reward functions, the rest of preparing a batch (tokenizing, advantages,
        # log-probs if any) and training_step's forward/backward; the optimizer step and the loop are what is left
        def _generate(self, *a, **kw):
            return timed("generate", super()._generate)(*a, **kw)

        def _calculate_rewards(self, *a, **kw):
            return timed("score", super()._calculate_rewards)(*a, **kw)

        def _generate_and_score_completions(self, *a, **kw):
            return timed("gen_total", super()._generate_and_score_completions)(*a, **kw)

        def training_step(self, *a, **kw):
            return timed("step", super().training_step)(*a, **kw)

    tok = AutoTokenizer.from_pretrained(model_dir)
    model = AutoModelForCausalLM.from_pretrained(model_dir, dtype=torch.float32)
    args = GRPOConfig(output_dir=tempfile.mkdtemp(), per_device_train_batch_size=case.micro, gradient_accumulation_steps=case.batch // case.micro,
                      num_generations=case.group, max_completion_length=case.max_len, max_steps=case.steps, learning_rate=1e-5,
                      lr_scheduler_type="constant", warmup_steps=0, beta=0.0, loss_type="grpo", scale_rewards="group", temperature=1.0,
                      use_cpu=True, bf16=False, report_to=[], logging_steps=1, save_strategy="no", seed=0, dataloader_num_workers=0, disable_tqdm=True)
    torch.set_num_threads(2)
    trainer = TimedGRPO(model=model, reward_funcs=reward, args=args, train_dataset=ds, processing_class=tok)
    t = time.perf_counter()
    trainer.train()
    wall = time.perf_counter() - t
    n = case.steps
    phases = {"generate": spent["generate"] / n, "score": spent["score"] / n,
              "prepare": (spent["gen_total"] - spent["generate"] - spent["score"]) / n, "train": (spent["step"] - spent["gen_total"]) / n,
              "other": (wall - spent["step"]) / n}
    return case.steps * case.batch / wall, phases


def _embrl_run(case: TRLCase, driver_fn: Callable, dataset_dir: str, async_mode: bool, *extra: str) -> tuple:
    d = driver_fn(tempfile.mkdtemp(), *extra, "rollout.backend=hf", "rollout.num_engines=1", f"rft.rollout_batch_size={case.prompts}",
                  f"rft.train_batch_size={case.batch}", f"rollout.n_samples_per_prompt={case.group}", f"rollout.micro_rollout_batch_size={case.rollout_micro}",
                  f"rft.micro_train_batch_size={case.micro}", f"rollout.generate_max_len={case.max_len}", "rollout.temperature=1.0",
                  "filter.enabled=false", f"rft.max_steps={case.steps}", "learner.learning_rate=1e-5", f"data.max_samples={case.prompts * case.steps}",
                  f"data.dataset_dir={dataset_dir}", f"rft.async_rollout={'true' if async_mode else 'false'}", "checkpoint.save_final=false")
    try:
        t = time.perf_counter()
        d.run()
        wall = time.perf_counter() - t
        trained, hist = d.counters["samples_trained"], d.history
    finally:
        d.shutdown()
    n = len(hist)
    phases = {k: sum(h[f"time/{k}"] for h in hist) / n for k in EMBRL_PHASES if k != "driver"}
    # scoring runs inside the generation phase (the driver waits on the reward worker there): not subtracted again
    phases["driver"] = sum(h["time/step"] - h["time/generate"] - h["time/logprobs"] - h["time/train"] - h["time/sync"] for h in hist) / n
    return trained / wall, phases


def bench_trl(shared: str, driver_fn: Callable, reinit_ray: Callable, row: Callable, smoke: bool = False) -> Optional[str]:
    """Returns why the section was skipped, or None."""
    try:
        import trl
    except ImportError:
        why = "trl not installed (pip install -e '.[bench]'): TRL side by side skipped"
        print(f"  trl            {why}", flush=True)
        return why
    from datasets import Dataset
    from transformers import AutoTokenizer

    from embrl.data.rft_dataset import load_rft_dataset
    from embrl.reward import RewardRules, load_action_map, score_response
    from embrl.rollout.mock import text_prompt

    amap, rules = load_action_map(), RewardRules()

    def plan_reward(prompts, completions, label, **kw):
        return [score_response(c if isinstance(c, str) else c[-1]["content"], lab, amap, rules).reward for c, lab in zip(completions, label)]

    model_dir = f"{shared}/tiny-text"
    tok = AutoTokenizer.from_pretrained(model_dir)
    base = load_rft_dataset(f"{shared}/rft-text").to_list()[:256]
    short_dir = f"{shared}/rft-short"
    if not os.path.isdir(os.path.join(short_dir, "hf")):
        Dataset.from_list(short_rows(base)).save_to_disk(os.path.join(short_dir, "hf"))
    for case in cases(smoke):
        rows = short_rows(base) if case.short else base
        rows = rows[: case.prompts * case.steps]  # both sides see the same prompts (no shuffling on either)
        chats = [[{"role": "user", "content": text_prompt(r["message"])}] for r in rows]
        ds = Dataset.from_list([{"prompt": c, "label": list(r["label"])} for c, r in zip(chats, rows)])
        ptoks = statistics.mean(len(tok.apply_chat_template(c, add_generation_prompt=True, tokenize=True, return_dict=True)["input_ids"]) for c in chats)
        sps: Dict[str, List[float]] = {"trl": [], "sync": [], "sync, old-logprob pass": [], "async": []}
        phases: Dict[str, List[Dict[str, float]]] = {"trl": [], "sync": [], "sync, old-logprob pass": []}
        for _ in range(case.runs):  # alternated, so a slow spell of the machine hits every side
            s, p = _trl_run(case, model_dir, ds, plan_reward)
            sps["trl"].append(s)
            phases["trl"].append(p)
            for mode, threads in (("sync", 2), ("sync, old-logprob pass", 2), ("async", 1)):
                reinit_ray(threads)  # sync: each phase has both cores; async: engine and learner run at once, one core each
                extra = ("rft.old_logprobs=pass",) if "pass" in mode else ()
                s, p = _embrl_run(case, driver_fn, short_dir if case.short else f"{shared}/rft-text", mode == "async", *extra)
                sps[mode].append(s)
                if mode in phases:
                    phases[mode].append(p)
            reinit_ray(1)
        sec = f"trl {case.name}"
        med = {k: statistics.median(v) for k, v in sps.items()}
        shape = f"{ptoks:.0f}-token prompts, group {case.group}, {case.batch}/step, {case.max_len} new, {case.steps} steps"
        row(sec, f"TRL {trl.__version__} GRPOTrainer, samples/s", med["trl"], "samples/s",
            f"median of {case.runs}: {' '.join(f'{x:.2f}' for x in sps['trl'])}; {shape}")
        for mode in ("sync", "sync, old-logprob pass", "async"):
            row(sec, f"embrl ({mode}), samples/s", med[mode], "samples/s", f"median of {case.runs}: {' '.join(f'{x:.2f}' for x in sps[mode])}")
            row(sec, f"embrl ({mode}) / TRL, medians", med[mode] / med["trl"], "ratio", "same model, data, group, batch, steps")
        for who, names in (("trl", TRL_PHASES), ("sync", EMBRL_PHASES), ("sync, old-logprob pass", EMBRL_PHASES)):
            p = _median_phases(phases[who])
            label = "TRL" if who == "trl" else f"embrl {who}"
            for k in names:
                note = "inside generate" if (who != "trl" and k == "score") else ""
                row(sec, f"{label} s/step: {k}", p[k], "s", note)
    return None
