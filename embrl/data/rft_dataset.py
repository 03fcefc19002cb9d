"""`embrl data alfred`: the per-step RFT dataset (one sample per trajectory x non-terminal step)."""

from __future__ import annotations

import json
import os
import statistics
from collections import Counter
from typing import Any, Callable, Dict, List, Optional

from tqdm import tqdm

from embrl.actions import get_action_space
from embrl.data.alfred import (
    ConversionReport,
    TrajectoryError,
    choose_annotations,
    count_unmapped,
    read_trajectories,
    rft_actions,
    save_image,
    step_image,
    warn_errors,
)
from embrl.eb_prompts import eb_prompt, training_prompt_files
from embrl.errors import ConfigError, InputError
from embrl.filenames import safe_filename
from embrl.prompts import check_length, eval_prompt, prompt_action_ids, rft_prompt, user_message
from embrl.reward import check_action_map
from embrl.safe_io import atomic_write, staged_dir


def _eb_alfred_steps(traj, protocol: str = "embrl_v0", expert_find: str = "receptacle"):
    """(expert EB-ALFRED actions, ALFRED step -> action span, the scene's action space), or None when the
    translated plan does not reach the goal."""
    from embrl.envs.episode import ExpertError, build_episode

    rec = {"task_dir": traj.task_dir, "trial": traj.trial, "task_type": traj.task_type, "pddl_params": traj.pddl_params,
           "scene": traj.scene, "anns": traj.anns, "high_pddl": traj.high_pddl}
    try:
        ep = build_episode(rec, protocol=protocol, expert_find=expert_find)
    except (ExpertError, KeyError, ValueError, TypeError, AttributeError):  # the row's fields, not our code
        return None
    env = ep.make_env(max_steps=10_000, render=False)
    for a in ep.expert_actions:
        if env.step(a)[2]:
            break
    if not env.success:
        return None
    return ep.expert_actions, ep.step_spans, env.action_space, env


def _token_counter(tokenizer_path: Optional[str]) -> Optional[Callable[[str], int]]:
    if not tokenizer_path:
        return None
    from transformers import AutoTokenizer

    tok = AutoTokenizer.from_pretrained(tokenizer_path)
    return lambda text: len(tok(text, add_special_tokens=False)["input_ids"])


def _describe(values: List[int]) -> Dict[str, float]:
    if not values:
        return {}
    return {"min": min(values), "mean": round(statistics.fmean(values), 2), "max": max(values)}


def check_inputs(cfg: Any) -> None:
    """`embrl data alfred`'s files (and a training run's, which builds its dataset when missing), before anything
    starts: the action map of the rft225 space and EmbodiedBench's prompt files (data.prompt_dir)."""
    check_action_map(cfg.reward.action_map)
    training_prompt_files(cfg.data)


def build_rft_samples(src: str, cfg: Any, images_root: Optional[str] = None, tokenizer_path: Optional[str] = None,
                      image_dir: Optional[str] = None, progress: bool = True, image_path_dir: Optional[str] = None):
    """Returns (rows, stats). Deterministic for the same input and config. Rendered observations are written to
    `image_dir` and recorded in the rows as under `image_path_dir` (default: image_dir; build_rft_dataset writes
    into a staged directory that is renamed to where the rows point). Each is rendered afresh and named by the
    trajectory's position in the input and the step, so two trajectories never share a file whatever their trials."""
    d = cfg.data
    space = get_action_space(d.action_space, cfg.reward.action_map if d.action_space == "rft225" else None)
    count_tokens = _token_counter(tokenizer_path)
    files = training_prompt_files(d)
    if files is not None and (d.prompt_template != "eb_alfred" or d.action_space != "eb_alfred"):
        raise ConfigError("'data.prompt_dir' renders EB-ALFRED's prompt with its per-scene ids: RFT needs 'data.prompt_template'="
                          f"eb_alfred and 'data.action_space'=eb_alfred (got {d.prompt_template}, {d.action_space})")
    report = ConversionReport()
    rows: List[dict] = []
    n_traj, repeated_steps = 0, 0
    trials_seen = Counter()  # a row's id names its trial: a trial met again (another task folder, or none) gets "#k"
    steps_per_traj, label_lens, prompt_lens = [], [], []
    length = Counter()
    image_source = Counter()
    task_types = Counter()
    renderer = None
    if image_dir and not images_root and d.render_observations:
        from embrl.envs.episode import render_trajectory

        renderer = render_trajectory
        os.makedirs(image_dir, exist_ok=True)
        image_path_dir = image_path_dir or image_dir
    trajs = read_trajectories(src, report)
    for traj in tqdm(trajs, desc="trajectories", disable=not progress, unit="traj"):
        n_traj += 1
        again = trials_seen[traj.trial]
        trials_seen[traj.trial] += 1
        row_tag = traj.trial if not again else f"{traj.trial}#{again}"  # ids seed the engines' requests: keep them unique
        try:
            actions = rft_actions(traj, report)
            unmapped = count_unmapped(actions, space, report) if d.action_space == "rft225" else []
            if unmapped and d.prompt_template != "rft":
                # the evaluation templates number every past action, and these have no number in the map
                raise TrajectoryError("unmapped_action", f"{traj.source}: the {d.prompt_template} prompt needs an id for "
                                                         f"every action; not in the {space.name} space: {unmapped}")
            if unmapped:
                report.errors.append(f"{traj.source}: kept; its labels hold actions outside the {space.name} space "
                                     f"as text: {unmapped}")
        except TrajectoryError as e:
            report.skipped[e.reason] += 1
            report.errors.append(str(e))
            continue
        eb_steps = None
        if d.action_space == "eb_alfred":  # labels in the evaluation's vocabulary: the expert's EB-ALFRED actions
            eb_steps = _eb_alfred_steps(traj, d.protocol, d.expert_find)
            if eb_steps is None:
                report.skipped["expert_incomplete"] += 1
                report.errors.append(f"{traj.source}: no EB-ALFRED expert plan reaches the goal")
                continue
        anns = choose_annotations(traj, d.annotation, d.seed)
        if not anns:
            report.skipped["no_annotation"] += 1
            report.errors.append(f"{traj.source}: no annotation with a task description")
            continue
        try:
            views = renderer(traj) if renderer is not None else []
        except (KeyError, ValueError, TypeError, AttributeError) as e:  # a scene the renderer cannot draw
            report.skipped["bad_scene"] += 1
            report.errors.append(f"{traj.source}: cannot render its scene: {type(e).__name__}: {e}")
            continue
        steps_per_traj.append(len(actions))
        task_types[traj.task_type] += 1
        rendered: Dict[int, str] = {}  # step -> its image, written once for all the annotations
        for ann_idx, ann in anns:
            instruction = str(ann["task_desc"]).strip()
            for n in range(len(actions)):
                history, label = actions[:n], actions[n:]
                eb_space = None
                if eb_steps is not None:
                    eb_actions, spans, eb_space, eb_env = eb_steps
                    if n >= len(spans):
                        continue
                    history, label = eb_actions[: spans[n][0]], eb_actions[spans[n][0]:]
                    if not label:
                        continue
                    if n > 0 and spans[n][0] == spans[n - 1][0]:
                        # an ALFRED step that adds no EB-ALFRED action (a GotoLocation folded into the next `find`)
                        # would repeat the prompt and label before it, and weigh that state twice
                        repeated_steps += 1
                        continue
                image = step_image(traj, n, images_root)
                if image is not None:
                    image_source["frames"] += 1
                elif n < len(views):
                    if n not in rendered:
                        name = f"{n_traj:06d}_{safe_filename(traj.trial)}_{n}.png"
                        save_image(views[n], os.path.join(image_dir, name))
                        rendered[n] = os.path.join(image_path_dir, name)
                    image = rendered[n]
                    image_source["rendered"] += 1
                else:
                    image_source["none"] += 1
                if d.prompt_template == "rft":
                    text = rft_prompt(instruction, history, space)
                else:
                    done = [{"action_id": (eb_space or space).id_of(a), "action_name": a, "env_feedback": "Last action executed successfully."} for a in history]
                    if files is not None:  # as `embrl eval` shows it under eval.protocol=embodiedbench
                        text = eb_prompt(files.system_prompt, eb_space.actions, files.examples, instruction, done, image is not None, d.n_shot)
                    else:
                        only = prompt_action_ids(eb_env, d.prompt_actions) if eb_steps is not None else None
                        text = eval_prompt(d.prompt_template, instruction, eb_space or space, done, only_ids=only,
                                           list_order=d.action_list_order)
                try:
                    text, chk = check_length(text, count_tokens, d.prompt_max_len, d.overlong)
                except ValueError as e:  # data.overlong=error: the row that is too long, not a traceback
                    raise InputError(f"{traj.source}: step {n}: {e} and 'data.overlong'=error; raise data.prompt_max_len "
                                     "or set data.overlong=drop or truncate") from None
                if not chk.kept:
                    length["dropped"] += 1
                    continue
                length["truncated"] += int(chk.truncated)
                if chk.tokens >= 0:
                    prompt_lens.append(chk.tokens)
                label_lens.append(len(label))
                rows.append({
                    "id": f"{row_tag}:{ann_idx}:{n}",
                    "task_id": traj.uid,
                    "trial": traj.trial,
                    "task_type": traj.task_type,
                    "annotation": ann_idx,
                    "step": n,
                    "num_steps": len(actions),
                    "instruction": instruction,
                    "history": history,
                    "label": label,
                    "image": image,
                    "message": json.dumps(user_message(text, image)),
                    "prompt_tokens": chk.tokens,
                    "action_space": space.name,
                })
        if d.max_samples is not None and len(rows) >= d.max_samples:
            rows = rows[: d.max_samples]
            break
    stats = {
        "source": src,
        "trajectories_read": n_traj,
        "trajectories_converted": len(steps_per_traj),
        "trajectories_skipped": dict(report.skipped),
        "bad_rows": report.bad_rows,
        "samples": len(rows),
        "repeated_steps_skipped": repeated_steps,
        "steps_per_trajectory": _describe(steps_per_traj),
        "label_length": _describe(label_lens),
        "prompt_tokens": _describe(prompt_lens) if prompt_lens else "not counted (no tokenizer)",
        "prompt_max_len": d.prompt_max_len,
        "overlong": {"policy": d.overlong, "dropped": length["dropped"], "truncated": length["truncated"]},
        "inferred_arguments": report.inferred,
        "unmapped_actions": dict(report.unmapped),
        "images": dict(image_source),
        "task_types": dict(sorted(task_types.items())),
        "annotation": d.annotation,
        "action_space": space.name,
        "errors": report.errors[:200],
    }
    return rows, stats


def build_rft_dataset(src: str, out: str, cfg: Any, images_root: Optional[str] = None, tokenizer_path: Optional[str] = None, progress: bool = True) -> Dict[str, Any]:
    """Writes `out/` (datasets.save_to_disk), `out/train.parquet` and `out/stats.json`; returns the stats.
    The whole of `out` is built beside it and swapped in when complete: an error or an interrupt leaves the previous
    dataset as it was, and nothing of the old one (a stale image, a link planted in it) is kept or written through."""
    from datasets import Dataset

    with staged_dir(out) as stage:
        rows, stats = build_rft_samples(src, cfg, images_root or cfg.data.images_root, tokenizer_path, image_dir=os.path.join(stage, "images"),
                                        progress=progress, image_path_dir=os.path.join(out, "images"))
        if not rows:
            dropped = stats["overlong"]["dropped"]
            if dropped:  # e.g. SmolLM2's tokenizer makes the paper's RFT prompt ~3,060 tokens, over the default 3000
                raise InputError(f"{src}: no sample could be built: all {dropped} prompts are longer than 'data.prompt_max_len'={stats['prompt_max_len']} "
                                 f"tokens of this model's tokenizer and 'data.overlong'=drop; raise data.prompt_max_len or set data.overlong=truncate")
            first = "; ".join(stats["errors"][:3]) or "the file holds no trajectory"
            raise InputError(f"{src}: no sample could be built from {stats['trajectories_read']} trajectories ({first})")
        ds = Dataset.from_list(rows)
        ds.save_to_disk(os.path.join(stage, "hf"))
        ds.to_parquet(os.path.join(stage, "train.parquet"))
        atomic_write(os.path.join(stage, "stats.json"), json.dumps(stats, indent=2))
        # before the swap, the last step: an interrupt after it finds the new output complete
        warn_errors(stats["errors"], os.path.join(out, "stats.json"))
        summary = {k: v for k, v in stats.items() if k != "errors"}
    return summary


def load_rft_dataset(path: str):
    from datasets import load_from_disk

    target = os.path.join(path, "hf") if os.path.isdir(os.path.join(path, "hf")) else path
    if not os.path.isdir(target):
        raise FileNotFoundError(f"RFT dataset not found at {path} (build it with `embrl data alfred`)")
    return load_from_disk(target)
