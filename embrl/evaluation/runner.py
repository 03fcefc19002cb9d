"""`embrl eval`: runs a policy through the protocol on a task set and writes EmbodiedBench-shaped records and a
per-subset summary (success rate, progress rate, environment steps, invalid-action ratio, output errors)."""

from __future__ import annotations

import json
import os
import re
import time
from collections import Counter
from typing import Any, Dict, List, Optional

from embrl.eb_prompts import PromptFiles, eb_prompt, load_habitat_prompt_files, load_prompt_files, plan_schema
from embrl.envs.episode import ExpertError, build_episode
from embrl.errors import ConfigError
from embrl.evaluation.invalid import invalid_action_rules, rule_table
from embrl.evaluation.policies import ExpertPolicy, ModelPolicy, RandomPolicy
from embrl.evaluation.protocol import EpisodeState, episode_record, run_protocol, summarize
from embrl.evaluation.stats import detectable_difference, fmt_ci
from embrl.evaluation.tasks import load_habitat_tasks, load_tasks
from embrl.filenames import safe_filename
from embrl.safe_io import OutputLock, atomic_open, printable, warn
from embrl.samples import SamplingParams

_RECORD = re.compile(r"^\d{3,}__.+\.json$")  # <index>__<task>.json, as _evaluate writes them


def make_policy(cfg: Any):
    e = cfg.eval
    if e.policy == "expert":
        return ExpertPolicy(), False
    if e.policy == "random":
        return RandomPolicy(e.seed), False
    from embrl.models.tiny import model_kind

    if e.backend == "vllm":
        from embrl.rollout.vllm_backend import VLLMBackend

        # an episode's prompt grows with its history: the model's own context bounds it, not data.prompt_max_len; every
        # replan repeats the previous prompt, and no weight changes during an evaluation: prefix caching always pays
        backend = VLLMBackend(cfg.model.path, cfg, max_model_len=cfg.rollout.max_model_len or model_context(cfg.model.path), prefix_caching=True)
    else:
        from embrl.rollout.hf import HFBackend

        backend = HFBackend(cfg.model.path, cfg.model, "cuda" if cfg.resources.use_gpu else "cpu")
    vl = model_kind(cfg.model.path) != "qwen2"
    params = SamplingParams(e.temperature, 1.0, -1, e.max_new_tokens, plan_schema(vl) if e.guided_json else None)
    policy = ModelPolicy(lambda reqs, p: backend.generate(reqs, p, 0), params, e.seed)
    policy.engine = backend
    return policy, vl


def model_context(path: str) -> int:
    with open(os.path.join(path, "config.json")) as f:
        conf = json.load(f)
    return int(conf.get("max_position_embeddings") or conf.get("text_config", {}).get("max_position_embeddings"))


def failure_cause(rec: Dict[str, Any], policy: str = "model") -> str:
    if rec.get("build_error"):
        return "scene: " + rec["build_error"]
    if rec.get("empty_plan"):
        return "empty plan"
    if rec["planner_output_error"] and rec["num_invalid_actions"] >= 10 and rec.get("protocol") == "embodiedbench":
        return "invalid-action limit, reached on unreadable plans"
    if rec["planner_output_error"]:
        if policy == "expert":
            return "the ALFRED expert plan ends before the goal holds (incomplete trajectory)"
        return "planner output had no readable plan"
    bad = [h for h in rec["trajectory"] if not h["success"]]
    if bad:
        return "invalid action: " + bad[-1]["env_feedback"].replace("Last action is invalid. ", "")
    if rec["num_steps"] >= 30:
        return "step limit"
    return "plan ended before the goal held"


def check_inputs(cfg: Any) -> None:
    """`embrl eval`'s files, before anything starts: with eval.domain=eb_habitat, EmbodiedBench's habitat configs and
    the sets named (EB-ALFRED's trajectories and prompt files are read before any model loads: evaluate)."""
    e = cfg.eval
    if e.domain != "eb_habitat":
        return
    from embrl.envs.habitat_tasks import EVAL_SUBSETS, TRAIN

    if not e.habitat_src or not os.path.isdir(e.habitat_src):
        raise ConfigError("'eval.domain'=eb_habitat needs 'eval.habitat_src': the directory of EmbodiedBench's habitat "
                          f"configs (instructions.yaml, dataset.yaml, habitat_examples.json); got {e.habitat_src}")
    for name in e.subsets:
        if name not in EVAL_SUBSETS + (TRAIN,):
            raise ConfigError(f"'eval.subsets' names '{name}', not an EB-Habitat set ({', '.join(EVAL_SUBSETS + (TRAIN,))})")


def prompt_files(cfg: Any) -> PromptFiles:
    e = cfg.eval
    folder = e.prompt_dir or (os.path.dirname(os.path.abspath(e.splits)) if e.splits else None)
    if folder is None:
        raise ConfigError("eval.protocol=embodiedbench with a model policy needs EmbodiedBench's prompt files: set "
                          "'eval.prompt_dir' (or 'eval.splits', whose folder is then used)")
    return load_prompt_files(folder, "eval.prompt_dir" if e.prompt_dir else "eval.splits' folder ('eval.prompt_dir")


def _eb_prompt_fn(files: PromptFiles, n_shot: int):
    def build(st: EpisodeState) -> str:
        return eb_prompt(files.system_prompt, st.env.action_space.actions, files.examples_for(st.subset), st.episode.instruction,
                         st.history, st.with_image, n_shot)
    return build


def evaluate(cfg: Any, policy=None, with_image: bool = False, batch_size: Optional[int] = None) -> Dict[str, Any]:
    started = time.time()
    e = cfg.eval
    habitat = e.domain == "eb_habitat"
    if not habitat and e.protocol == "embodiedbench":
        # embrl's own prompt options, which EmbodiedBench's prompt (its whole list, id first) has no place for
        for key, default, what in (("prompt_actions", "all", "shortens"), ("action_list_order", "id_first", "reorders")):
            value = getattr(cfg.data, key)
            if value != default:
                raise ConfigError(f"'data.{key}={value}' {what} embrl's own prompt's action list; 'eval.protocol=embodiedbench' shows "
                                  f"EmbodiedBench's: use 'eval.protocol=embrl_v0' or 'data.{key}={default}'")
    tasks = [] if habitat else load_tasks(e.src, e.splits, list(e.subsets), e.max_episodes, e.episode_pick)
    habitat_eps, habitat_examples = load_habitat_tasks(e.habitat_src, list(e.subsets), e.max_episodes, e.habitat_seed) if habitat else ([], [])
    needs_prompt = e.protocol == "embodiedbench" and (
        e.policy == "model" if policy is None else getattr(policy, "name", "") == "model")
    files = None
    if needs_prompt:  # before any model loads
        files = load_habitat_prompt_files(e.habitat_src) if habitat else prompt_files(cfg)
    own = policy is None
    if own:
        policy, with_image = make_policy(cfg)
    try:
        return _evaluate(cfg, policy, with_image, batch_size, tasks, habitat_eps, habitat_examples, files, started)
    finally:
        if own:
            getattr(getattr(policy, "engine", None), "shutdown", lambda: None)()


def _evaluate(cfg: Any, policy, with_image: bool, batch_size: Optional[int], tasks, habitat_eps, habitat_examples,
              files: Optional[PromptFiles], started: float) -> Dict[str, Any]:
    e = cfg.eval
    os.makedirs(e.out, exist_ok=True)
    image_dir = os.path.join(e.out, "images") if with_image else None
    if image_dir:
        os.makedirs(image_dir, exist_ok=True)
    examples: List[str] = []
    records: List[Dict[str, Any]] = []
    states: List[EpisodeState] = []
    put_counts: Dict[str, Dict[str, int]] = {}  # subset -> EmbodiedBench's put_count_dict, which one subset shares
    for t in tasks:
        try:
            ep = build_episode(t.record, instruction=t.instruction, protocol=e.protocol)
        except (TypeError, AttributeError) as err:  # a field of a shape task_problem does not know: this task only
            warn(f"skipped {t.record.get('task_dir', '')}/{t.record.get('trial', '')} ({t.subset} task {t.index}): "
                 f"{type(err).__name__}: {err}")
            continue
        except (ExpertError, KeyError, ValueError) as err:
            records.append({"task": t.uid, "subset": t.subset, "index": t.index, "instruction": t.instruction, "task_type": t.record.get("task_type"),
                            "task_success": 0.0, "task_progress": 0.0, "num_steps": 0, "planner_steps": 0, "planner_output_error": 0,
                            "num_invalid_actions": 0, "trajectory": [], "build_error": str(err), "protocol": e.protocol})
            continue
        shared = put_counts.setdefault(t.subset, {}) if e.put_count_scope == "subset" and e.protocol == "embodiedbench" else None
        env = ep.make_env(e.max_env_steps, e.max_invalid_actions, render=with_image, put_counts=shared)
        states.append(EpisodeState(f"{t.subset}/{t.index}", t.subset, ep, env, image_dir, examples, with_image, protocol=e.protocol,
                                   prompt_fn=_eb_prompt_fn(files, e.n_shot) if files else None, prompt_actions=cfg.data.prompt_actions,
                                   list_order=cfg.data.action_list_order, record_calls=e.record_calls))
    if habitat_eps:
        examples[:] = habitat_examples
        for name, i, ep in habitat_eps:
            env = ep.make_env(e.max_env_steps, e.max_invalid_actions, render=with_image, protocol=e.protocol)
            states.append(EpisodeState(f"{name}/{i}", name, ep, env, image_dir, examples, with_image, template="eb_habitat",
                                       protocol=e.protocol, prompt_fn=_eb_prompt_fn(files, e.n_shot) if files else None,
                                       record_calls=e.record_calls))
    for batch in episode_batches(states, batch_size or e.batch_size, sequential=bool(put_counts)):
        run_protocol(batch, policy)
    records += [episode_record(s) for s in states]
    records.sort(key=lambda r: (r["subset"], r["index"]))
    _drop_old_records(os.path.join(e.out, "episodes"))
    _drop_old_records(os.path.join(e.out, "calls"), ".jsonl")
    calls = {(s.subset, int(s.key.rsplit("/", 1)[1])): s.calls for s in states}
    for r in records:
        # a subset may hold one trajectory twice (two instructions): the position in the subset keeps both records
        name = f"{r['index']:03d}__{safe_filename(r['task'].replace('/', '__'))}"
        d = os.path.join(e.out, "episodes", safe_filename(r["subset"]))
        os.makedirs(d, exist_ok=True)
        with atomic_open(os.path.join(d, name + ".json")) as f:
            json.dump(r, f, indent=1)
        kept = calls.get((r["subset"], r["index"]))
        if kept:
            d = os.path.join(e.out, "calls", safe_filename(r["subset"]))
            os.makedirs(d, exist_ok=True)
            with atomic_open(os.path.join(d, name + ".jsonl")) as f:
                f.writelines(json.dumps(c) + "\n" for c in kept)
    summary = summarize(records)
    failures = Counter(failure_cause(r, e.policy) for r in records if not r["task_success"])
    result = {"policy": e.policy, "domain": e.domain, "protocol": e.protocol, "summary": summary, "failures": dict(failures.most_common()),
              "invalid_actions": invalid_action_rules(records), "episodes": len(records),
              "max_episodes": e.max_episodes, "episode_pick": e.episode_pick,
              "backend": e.backend if e.policy == "model" else None,
              "seconds": time.time() - started}  # the engine's start included
    with atomic_open(os.path.join(e.out, "summary.json")) as f:
        json.dump(result, f, indent=2)
    with atomic_open(os.path.join(e.out, "summary.md")) as f:
        f.write(summary_table(summary) + "\n")
        if result["invalid_actions"]:
            f.write("\n" + "\n".join(rule_table(result["invalid_actions"])) + "\n")
    return result


def episode_batches(states: List[EpisodeState], size: int, sequential: bool) -> List[List[EpisodeState]]:
    """The lockstep batches. sequential: at most one episode of a subset per batch, in the subset's order, so that
    a counter its episodes share (EmbodiedBench's put_count_dict) sees them one after another, as its evaluator runs
    them; a batch then holds one episode of each subset still running."""
    if not sequential:
        return [states[i: i + size] for i in range(0, len(states), size)]
    queues: Dict[str, List[EpisodeState]] = {}
    for s in sorted(states, key=lambda s: int(s.key.rsplit("/", 1)[1])):
        queues.setdefault(s.subset, []).append(s)
    batches = []
    while any(queues.values()):
        batch = []
        for q in queues.values():
            if q and len(batch) < size:
                batch.append(q.pop(0))
        batches.append(batch)
    return batches


def _drop_old_records(folder: str, ext: str = ".json") -> None:
    """An earlier evaluation's episode records (or recorded calls, ext .jsonl) in this eval.out (other episodes or
    subsets), so that the folder holds what summary.json counts; only files named as records are removed."""
    if not os.path.isdir(folder):
        return
    for sub in os.scandir(folder):
        if sub.is_dir():
            for f in os.scandir(sub.path):
                if f.name.endswith(ext) and _RECORD.match(f.name[: -len(ext)] + ".json") and f.is_file():
                    os.remove(f.path)


def summary_table(summary: Dict[str, Dict[str, float]]) -> str:
    """The table printed and written to summary.md; subset names come from the user's files, so they are escaped.
    Each rate carries its 95% interval in the same cell (the column count stays), and a note under the table says
    what difference a comparison on as many episodes could resolve: a reader comparing two such tables needs both."""
    lines = ["| subset | episodes | success rate [95% CI] | progress rate [95% CI] | env steps | invalid-action ratio | output errors | "
             "parseable | format reward |",
             "|---|---|---|---|---|---|---|---|---|"]
    for name, s in summary.items():
        lines.append(f"| {printable(name)} | {s['episodes']} | {_with_ci(s['success_rate'], s.get('success_ci'))} | "
                     f"{_with_ci(s['progress_rate'], s.get('progress_ci'))} | {s['env_steps']:.2f} | "
                     f"{s['invalid_action_ratio']:.3f} | {s['planner_output_errors']} | {s['parseable_fraction']:.3f} | {s['format_reward_mean']:.3f} |")
    return "\n".join(lines + ["", _interval_note(sorted({s["episodes"] for s in summary.values()}))])


def _with_ci(rate: float, ci) -> str:
    # a summary read back from before the intervals has none: the rate alone, not a made-up interval
    return f"{rate:.3f} {fmt_ci(ci)}" if ci else f"{rate:.3f}"


def _interval_note(counts: List[int]) -> str:
    """The intervals' methods, and per episode count the smallest success-rate difference a comparison detects
    (embrl/evaluation/stats.py: detectable_difference, alpha 0.05, power 0.8)."""
    detect = ", ".join(f"{detectable_difference(n):.3f} at {n} episodes" for n in counts if n > 0)
    return ("95% intervals: Wilson score (success), bootstrap over episodes (progress). Smallest success-rate difference "
            f"a comparison on as many episodes detects (alpha 0.05, power 0.8): {detect or '-'}.")


def run_eval(cfg: Any) -> Dict[str, Any]:
    lock = OutputLock(cfg.eval.out, "eval.out").acquire()  # before anything loads: a busy or read-only directory fails now
    try:
        result = evaluate(cfg)
    finally:
        lock.release()
    print(summary_table(result["summary"]))
    if result["failures"]:
        print("failures by cause:")
        for cause, n in result["failures"].items():  # a cause quotes the task's own fields and the planner's output
            print(f"  {n:4d}  {printable(cause)}")
    out = printable(cfg.eval.out)
    print(f"records: {out}/episodes/, summary: {out}/summary.json")
    return result
