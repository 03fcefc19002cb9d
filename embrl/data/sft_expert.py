"""`embrl data sft-expert`: SFT rows rendered from expert trajectories (the paper distilled its SFT targets from a
proprietary model, which is out of reach): the EB-ALFRED prompt, the observation, and an assistant turn that is
a JSON plan in the EB-ALFRED vocabulary, its text fields written from the trajectory's annotations."""

from __future__ import annotations

import copy
import json
import os
import random
from collections import Counter
from typing import Any, Dict, List, Optional

from tqdm import tqdm

from embrl.actions import ActionSpace
from embrl.data.alfred import ConversionReport, read_trajectories, save_image, warn_errors
from embrl.eb_prompts import eb_prompt, training_prompt_files
from embrl.envs.episode import Episode, ExpertError, build_episode
from embrl.envs.render import render_world
from embrl.errors import InputError
from embrl.filenames import safe_filename
from embrl.prompts import eval_prompt, prompt_action_ids
from embrl.safe_io import atomic_open, read_json, staged_dir


def _sentence(text: str) -> str:
    text = " ".join(str(text).split()).strip()
    if not text:
        return ""
    text = text[0].upper() + text[1:]
    return text if text[-1] in ".!?" else text + "."


def _visible_summary(env) -> str:
    w = env.world
    if w.place is None:
        return "I am at the starting position; the objects the task needs are not in view yet."
    items = [c.name for c in w.scene.children(w.place)][:6]
    held = f" I am holding the {w.holding}." if w.holding else ""
    return f"I am at the {w.place}" + (f"; I can see {', '.join(items)}." if items else ".") + held


def _solve_length(ep: Episode) -> int:
    """How many of the expert's actions reach the goal (0: they never do)."""
    env = ep.make_env(render=False)
    for i, a in enumerate(ep.expert_actions):
        if env.step(a)[2]:
            return i + 1 if env.success else 0
    return len(ep.expert_actions) if env.success else 0


def plan_step(action_id: int, name: str, order: str = "id_first") -> dict:
    """One executable-plan step; `name_first` writes the name before the id, so a small model decides the action in
    words and then copies the id that the prompt's list gives that name."""
    if order == "name_first":
        return {"action_name": name, "action_id": action_id}
    return {"action_id": action_id, "action_name": name}


def expert_target(ep: Episode, space: ActionSpace, descs: List[str], env, start: int = 0, style: str = "annotated",
                  order: str = "id_first") -> str:
    """The assistant turn: reasoning/visual/language fields from the annotations, the remaining expert plan.
    `compact` keeps the four keys with short text, for CPU-sized models whose generation budget is small."""
    plan = [plan_step(space.id_of(a), space.name_of(space.id_of(a)), order) for a in ep.expert_actions[start:]]
    if style == "compact":
        return json.dumps({"reasoning_and_reflection": _sentence(ep.instruction), "visual_state_description": "",
                           "language_plan": "", "executable_plan": plan})
    steps = " ".join(_sentence(d) for d in descs if str(d).strip())
    obj = {
        "reasoning_and_reflection": f"The instruction is: {_sentence(ep.instruction)} Following it takes these steps: {steps}".strip(),
        "visual_state_description": _visible_summary(env),
        "language_plan": steps or _sentence(ep.instruction),
        "executable_plan": plan,
    }
    return json.dumps(obj)


def _history_entry(info: Dict[str, Any], fallback: str) -> Dict[str, Any]:
    return {"action_id": info["action_id"], "action_name": info["action_description"] or fallback, "env_feedback": info["env_feedback"]}


def expert_state(ep: Episode, k: int):
    """The environment after the expert's first k actions, with the history as the planner sees it: the state an
    RFT per-step prompt of step k shows (every action succeeded)."""
    env = ep.make_env(render=False)
    history = []
    for a in ep.expert_actions[:k]:
        _, _, _, info = env.step(a)
        history.append(_history_entry(info, str(a)))
    return env, history


def replan_state(ep: Episode, k: int, rng: random.Random, attempts: int = 12):
    """The environment after the expert's first k actions and one action that fails there (what the evaluation
    replans after), with the history as the planner sees it; the failed action changes nothing but the feedback."""
    env, history = expert_state(ep, k)
    space = env.action_space
    for _ in range(attempts):
        probe = copy.deepcopy(env)  # an action that succeeds would change the state: try it on a copy
        wrong = rng.randrange(len(space))
        _, _, _, info = probe.step(wrong)
        if not info["last_action_success"]:
            history.append(_history_entry(info, space.name_of(wrong)))
            return probe, history
    return env, history


def build_sft_rows(src: str, out_dir: str, cfg: Any, examples: Optional[List[str]] = None, progress: bool = True):
    """One row per trajectory (its first planning step) or, with data.annotation=all, one per annotation.
    Images go to out_dir/images, each rendered afresh and named by the trajectory's position in the input (two
    trajectories with one trial, or none, never share a file)."""
    os.makedirs(os.path.join(out_dir, "images"), exist_ok=True)
    rows, errors, counts = [], [], Counter()
    report = ConversionReport()  # unreadable rows, named by file and line
    files = training_prompt_files(cfg.data)
    if files is not None and examples:
        raise InputError("the SFT rows take EmbodiedBench's in-context examples from 'data.prompt_dir' ('data.n_shot'); "
                         "drop --examples")

    def prompt_for(ep: Episode, space: ActionSpace, history=(), vision: bool = False, only=None) -> str:
        if files is not None:  # what `embrl eval` shows under eval.protocol=embodiedbench, eval.n_shot=data.n_shot
            return eb_prompt(files.system_prompt, space.actions, files.examples, ep.instruction, history, vision, cfg.data.n_shot)
        return eval_prompt("eb_alfred", ep.instruction, space, history, examples=examples or (), only_ids=only,
                           list_order=cfg.data.action_list_order)

    for t_idx, traj in enumerate(tqdm(read_trajectories(src, report), desc="trajectories", disable=not progress, unit="traj")):
        stem = f"{t_idx:06d}_{safe_filename(traj.trial)}"
        start_image = None  # the same scene for every annotation: rendered once
        rec = {"task_dir": traj.task_dir, "trial": traj.trial, "task_type": traj.task_type, "pddl_params": traj.pddl_params,
               "scene": traj.scene, "anns": traj.anns, "high_pddl": traj.high_pddl}
        anns = list(enumerate(traj.anns)) if cfg.data.annotation == "all" else list(enumerate(traj.anns))[:1]
        for ann_idx, ann in anns:
            try:
                ep = build_episode(rec, annotation=ann_idx, protocol=cfg.data.protocol, expert_find=cfg.data.expert_find)
            except (ExpertError, KeyError, ValueError, TypeError, AttributeError) as e:  # the row's fields, not our code
                errors.append(f"{traj.source}: cannot build its episode: {type(e).__name__}: {e}")
                counts["skipped"] += 1
                break
            solve_len = _solve_length(ep)
            if not solve_len:
                errors.append(f"{traj.source}: the expert plan does not reach the goal (incomplete ALFRED trajectory)")
                counts["skipped"] += 1
                break
            env = ep.make_env(render=False)
            space = env.action_space
            images = []
            if cfg.data.render_observations:  # text-only models take the rows without the image
                if start_image is None:
                    start_image = os.path.join("images", f"{stem}_start.png")  # relative to the dataset, as LLaMA-Factory reads it
                    save_image(render_world(env.world), os.path.join(out_dir, start_image))
                images = [start_image]
            only = prompt_action_ids(env, cfg.data.prompt_actions)
            prompt = prompt_for(ep, space, vision=bool(images), only=only)
            rows.append({
                "messages": [{"role": "user", "content": "<image>" * len(images) + prompt},
                             {"role": "assistant", "content": expert_target(ep, space, ann.get("high_descs", []), env, style=cfg.data.sft_target,
                                                                       order=cfg.data.sft_plan_order)}],
                "images": images,
                "task_id": ep.uid, "task_type": ep.task_type, "num_actions": len(ep.expert_actions),
            })
            counts[ep.task_type] += 1
            n_steps = solve_len  # replanning after the goal is reached means nothing

            def mid_task_row(menv, history, k: int, kind: str):
                """A row planning the rest from step k: `replan` (a failed action last) or `step` (none failed)."""
                descs = ann.get("high_descs", [])
                descs = descs[k:] if len(descs) == n_steps else descs  # aligned with the plan only when one per action
                m_images = []
                if images:  # the observation where the planning happens
                    m_images = [os.path.join("images", f"{stem}_{ann_idx}_{kind}{k}.png")]
                    save_image(render_world(menv.world), os.path.join(out_dir, m_images[0]))
                prompt = prompt_for(ep, space, history, vision=bool(m_images), only=only)
                rows.append({
                    "messages": [{"role": "user", "content": "<image>" * len(m_images) + prompt},
                                 {"role": "assistant", "content": expert_target(ep, space, descs, menv, start=k, style=cfg.data.sft_target,
                                                                           order=cfg.data.sft_plan_order)}],
                    "images": m_images, "task_id": ep.uid, "task_type": ep.task_type, "num_actions": n_steps - k, f"{kind}_from": k,
                })
                counts[f"{kind}_rows"] += 1

            rng = random.Random(f"{cfg.data.seed}:{ep.uid}:{ann_idx}")
            for k in sorted(rng.sample(range(1, n_steps), min(cfg.data.sft_replan_rows, n_steps - 1))) if n_steps > 1 else []:
                mid_task_row(*replan_state(ep, k, rng), k, "replan")
            # where RFT asks: the first action of an ALFRED high-level step (one may expand to several actions);
            # its own stream: adding step rows leaves the replan rows as they were
            starts = sorted({a for a, _ in ep.step_spans if 0 < a < n_steps})
            srng = random.Random(f"{cfg.data.seed}:{ep.uid}:{ann_idx}:steps")
            for k in sorted(srng.sample(starts, min(cfg.data.sft_step_rows, len(starts)))):
                mid_task_row(*expert_state(ep, k), k, "step")
    return rows, {"rows": len(rows), "task_types": {k: v for k, v in counts.items() if k not in ("skipped", "replan_rows", "step_rows")},
                  "replan_rows": counts["replan_rows"], "step_rows": counts["step_rows"], "skipped": counts["skipped"], "bad_rows": len(report.errors),
                  "errors": (report.errors + errors)[:100]}


def check_inputs(cfg: Any) -> None:
    """`embrl data sft-expert`'s files, before anything is written: EmbodiedBench's prompt files (data.prompt_dir)."""
    training_prompt_files(cfg.data)


def build_sft_expert(src: str, out: str, cfg: Any, examples_path: Optional[str] = None, progress: bool = True) -> Dict[str, Any]:
    """Writes out/sft.jsonl, out/images/ and out/stats.json. The whole of `out` is built beside it and swapped in
    when complete: an error or an interrupt leaves the previous rows as they were, and nothing of the old directory
    (a stale image, a planted link) is kept or written through."""
    examples = None
    if examples_path:
        examples = read_json(examples_path)
        if not isinstance(examples, list) or not all(isinstance(x, str) for x in examples):
            raise InputError(f"{examples_path}: --examples must be a JSON list of strings (in-context examples)")
        examples = examples[:1]  # one in-context example keeps the prompt within cutoff_len
    with staged_dir(out) as stage:
        rows, stats = build_sft_rows(src, stage, cfg, examples, progress)
        if not rows:
            first = "; ".join(stats["errors"][:3]) or "the file holds no trajectory"
            raise InputError(f"{src}: no SFT row could be built ({first})")
        with atomic_open(os.path.join(stage, "sft.jsonl")) as f:
            for r in rows:
                f.write(json.dumps(r) + "\n")
        with atomic_open(os.path.join(stage, "stats.json")) as f:
            json.dump(stats, f, indent=2)
        # before the swap, the last step: an interrupt after it finds the new output complete
        warn_errors(stats["errors"], os.path.join(out, "stats.json"))
        summary = {k: v for k, v in stats.items() if k != "errors"}
    return summary
