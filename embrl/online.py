"""Online multi-turn rollouts as plain functions: a group of n episodes of one task played through EmbodiedBench's
protocol (plan -> execute until an action fails -> feedback -> replan, up to its limits) against any generate
function, each episode returned as one multi-turn trajectory (embrl/multiturn.py); and the online reward.

The env worker actor (actors/env_worker.py) holds one EpisodeRunner; the generate function it passes calls one
rollout engine, so every turn of a group comes from that engine's current policy version."""

from __future__ import annotations

import json
import os
import time
from dataclasses import dataclass
from typing import Any, Callable, Dict, List, Optional, Sequence, Tuple

from embrl.errors import ConfigError, InputError
from embrl.evaluation.protocol import EpisodeState, step_once
from embrl.multiturn import DROP, OK, Turn, check_context, feedback_ids, trajectory_sample
from embrl.prompts import check_length, user_message
from embrl.samples import Group, PromptRequest, Sample, request_seed

GenerateFn = Callable[[List[PromptRequest]], List[Group]]


# ---------------------------------------------------------------------------------------------- tasks


def check_inputs(cfg: Any) -> None:
    """reward.mode=online: what its episodes come from (ALFRED trajectories, or EmbodiedBench's habitat configs and a
    generated set), before anything starts."""
    o = cfg.online
    if cfg.reward.mode != "online":
        return
    if o.domain == "eb_habitat":
        from embrl.envs.habitat_tasks import EVAL_SUBSETS, TRAIN

        if not o.habitat_src or not os.path.isdir(o.habitat_src):
            raise ConfigError("'online.domain'=eb_habitat needs 'online.habitat_src': the directory of EmbodiedBench's habitat "
                              f"configs (instructions.yaml, dataset.yaml); got {o.habitat_src}")
        if o.habitat_subset not in EVAL_SUBSETS + (TRAIN,):
            raise ConfigError(f"'online.habitat_subset' is '{o.habitat_subset}', not an EB-Habitat set ({', '.join(EVAL_SUBSETS + (TRAIN,))})")
    elif not os.path.exists(o.src or cfg.data.src):
        raise ConfigError(f"'reward.mode'=online runs episodes of the ALFRED trajectories in 'online.src' (null: 'data.src'); "
                          f"not found: {o.src or cfg.data.src}")


def load_task_records(src: str, max_tasks: Optional[int], protocol: str) -> Tuple[List[Dict[str, Any]], Dict[str, Any], List[str]]:
    """EB-ALFRED: the trajectories whose episode builds (its expert plan reaches the goal in the symbolic scene):
    feeder rows ({id, message, label}), the built episodes by uid for the env workers, and why the others were left
    out."""
    from embrl.envs.episode import ExpertError, build_episode
    from embrl.evaluation.tasks import _records, task_problem

    rows, episodes, skipped = [], {}, []
    for uid, rec in sorted(_records(src).items()):
        if max_tasks and len(rows) >= max_tasks:
            break
        problem = task_problem(rec)  # a field of the wrong type would otherwise crash the episode builder
        if problem:
            skipped.append(f"{uid}: {problem}")
            continue
        try:
            ep = build_episode(rec, protocol=protocol)
        except (ExpertError, KeyError, ValueError) as err:
            skipped.append(f"{uid}: {err}")
            continue
        rows.append({"id": uid, "message": "", "label": list(ep.expert_actions)})
        episodes[uid] = ep
    if not rows:
        raise InputError(f"{src}: no episode could be built from {len(skipped)} trajectories (first: {skipped[:3]})")
    return rows, episodes, skipped


def load_habitat_episodes(src: str, subset: str, max_tasks: Optional[int], seed: int) -> Tuple[List[Dict[str, Any]], Dict[str, Any], List[str]]:
    """EB-Habitat: one set generated from EmbodiedBench's habitat configs (every episode carries a checked expert
    plan), as rows and episodes by uid; and the in-context examples of its prompt."""
    from embrl.envs.habitat_tasks import generate, load_habitat

    data = load_habitat(src)
    eps = generate(data, subset, n=max_tasks, seed=seed)
    return [{"id": ep.uid, "message": "", "label": list(ep.expert_actions)} for ep in eps], {ep.uid: ep for ep in eps}, list(data.examples)


# ---------------------------------------------------------------------------------------------- rewards


def online_reward(episode: Dict[str, Any], progress_weight: float, turn_format_weight: float) -> Tuple[float, float, float]:
    """(reward, success, format): success (0/1) + progress_weight x progress + turn_format_weight x the mean of the
    planner turns' format rewards (each in [0, 0.5], the paper's format reward of that turn's output)."""
    success = float(episode["success"])
    fmts = episode.get("turn_format_rewards") or [0.0]
    fmt = sum(fmts) / len(fmts)
    return success + progress_weight * float(episode["progress"]) + turn_format_weight * fmt, success, fmt


# ---------------------------------------------------------------------------------------------- the episode loop


@dataclass
class Limits:
    protocol: str = "embodiedbench"
    max_env_steps: int = 30
    max_invalid: int = 10
    max_planner_steps: int = 30
    prompt_max_len: int = 3000
    overlong: str = "drop"

    @classmethod
    def from_config(cls, cfg: Any) -> "Limits":
        o = cfg.online
        return cls(o.protocol, o.max_env_steps, o.max_invalid_actions, o.max_planner_steps, cfg.data.prompt_max_len, cfg.data.overlong)


def feedback_text(new_steps: Sequence[Dict[str, Any]], first_index: int) -> str:
    """What the planner reads after its plan ran: each executed action with the environment's feedback (the lines of
    EmbodiedBench's action history), or that nothing ran."""
    lines = ["## Environment feedback:"]
    for j, h in enumerate(new_steps):
        lines.append(f"Step {first_index + j}, action id {h['action_id']}, {h['action_name']}, env feedback: {h['env_feedback']}")
    if not new_steps:
        lines.append("No action was executed: the output held no executable plan.")
    lines.append("Plan the next actions from the current state, in the same JSON format.")
    return "\n".join(lines)


class EpisodeRunner:
    """Plays groups of built episodes (EB-ALFRED or EB-Habitat; every env is a fresh copy of the episode's scene).
    `proc` is the policy's processor or tokenizer; `template` and `examples` make the domain's prompt."""

    def __init__(self, proc: Any, episodes: Dict[str, Any], limits: Limits, template: str = "eb_alfred", examples: Sequence[str] = (),
                 eb_prompt: Optional[Tuple[Any, int]] = None, prompt_actions: str = "all", list_order: str = "id_first"):
        from embrl.models.processor import tokenizer_of

        self.proc = proc
        self.tok = tokenizer_of(proc)
        self.episodes = episodes
        self.limits = limits
        self.template, self.examples = template, list(examples)
        # (EmbodiedBench's prompt files, n_shot): the first prompt is EmbodiedBench's, character for character the SFT
        # rows' (data.prompt_dir); None: embrl's template
        self.prompt_fn = None
        if eb_prompt is not None:  # `embrl eval`'s own builder: a "train" episode takes the files' examples, as SFT rows do
            from embrl.evaluation.runner import _eb_prompt_fn

            self.prompt_fn = _eb_prompt_fn(*eb_prompt)
        self.prompt_actions = prompt_actions  # data.prompt_actions of embrl's template (scene: the scene's own actions)
        self.list_order = list_order  # data.action_list_order of that list

    def episode(self, uid: str):
        if uid not in self.episodes:
            raise KeyError(f"task {uid} is not among the environment worker's episodes")
        return self.episodes[uid]

    def _prompt_ids(self, st: EpisodeState) -> Optional[List[int]]:
        from embrl.models.processor import chat_text

        lim = self.limits

        def encode(text: str) -> List[int]:
            msgs = json.loads(json.dumps(user_message(text, None)))
            return self.tok(chat_text(self.proc, msgs, vl=False), add_special_tokens=False)["input_ids"]

        text = json.loads(st.message())[0]["content"][-1]["text"]
        # the first prompt takes the single-turn policy itself (truncate keeps its head and instruction tail)
        text, chk = check_length(text, lambda t: len(encode(t)), lim.prompt_max_len, lim.overlong)
        return encode(text) if chk.kept else None

    def run_group(self, req: PromptRequest, generate: GenerateFn) -> Tuple[Optional[Group], Dict[str, float]]:
        """n episodes of `req.uid`, advanced together (one generate call per round of planner turns). Returns the
        group of trajectories (None when the overlong policy dropped it) and timing/size statistics."""
        lim = self.limits
        ep = self.episode(req.uid)
        # an EB-ALFRED episode was built under its protocol; an EB-Habitat one takes the protocol's rules and progress here
        extra = {"protocol": lim.protocol} if self.template == "eb_habitat" else {}
        states = [EpisodeState(f"{req.uid}#{i}", "train", ep, ep.make_env(lim.max_env_steps, lim.max_invalid, render=False, **extra), None,
                               self.examples, with_image=False, template=self.template, protocol=lim.protocol, prompt_fn=self.prompt_fn,
                               prompt_actions=self.prompt_actions, list_order=self.list_order)
                  for i in range(req.n)]
        stats = {"generate_seconds": 0.0, "env_seconds": 0.0, "turns": 0, "generated_tokens": 0, "episodes": req.n, "dropped": 0}
        prompt = self._prompt_ids(states[0])  # the same first prompt for the whole group
        if prompt is None:
            stats["dropped"] = 1
            return None, stats
        contexts = [list(prompt) for _ in states]
        turns: List[List[Turn]] = [[] for _ in states]
        truncated = [False] * len(states)
        while True:
            live = [i for i, st in enumerate(states) if not st.done]
            if not live:
                break
            reqs = []
            for i in live:
                st = states[i]
                done_steps = sum(1 for h in st.history if h["success"])
                reqs.append(PromptRequest(req.key, req.uid, "[]", list(ep.expert_actions[done_steps:]), 1,
                                          request_seed(req.seed, f"{req.uid}#{i}", len(turns[i]), 0),
                                          prompt_ids=contexts[i], action_space=list(st.env.action_space.actions)))
            t0 = time.time()
            groups = generate(reqs)
            stats["generate_seconds"] += time.time() - t0
            t0 = time.time()
            for i, g in zip(live, groups):
                st, s = states[i], g.samples[0]
                before = len(st.history)
                step_once(st, s.response_text, lim.max_planner_steps)
                turn = Turn(list(s.response_ids), list(s.engine_logprobs), s.response_text, s.policy_version, s.engine_id,
                            s.finish_reason, format_reward=st.format_rewards[-1])
                turns[i].append(turn)
                stats["turns"] += 1
                stats["generated_tokens"] += len(s.response_ids)
                if st.done:
                    continue
                turn.feedback_ids = feedback_ids(self.tok, feedback_text(st.history[before:], before),
                                                 bool(turn.ids) and turn.ids[-1] == self.tok.eos_token_id)
                nxt = contexts[i] + turn.ids + turn.feedback_ids
                verdict = check_context(len(nxt), lim.prompt_max_len, lim.overlong, f"task {req.uid} episode {i} turn {len(turns[i]) + 1}")
                if verdict == DROP:
                    stats["env_seconds"] += time.time() - t0
                    stats["dropped"] = 1
                    return None, stats
                if verdict != OK:  # truncate: the episode ends before the turn that would not fit
                    st.done = truncated[i] = True
                    continue
                contexts[i] = nxt
            stats["env_seconds"] += time.time() - t0
        samples = [trajectory_sample(req.key, req.uid, i, prompt, turns[i], req.label, self._outcome(st, truncated[i]))
                   for i, st in enumerate(states)]
        return Group(req.key, req.uid, samples), stats

    @staticmethod
    def _outcome(st: EpisodeState, truncated: bool) -> Dict[str, Any]:
        env = st.env
        return {"success": float(env.success), "progress": float(env.progress) if st.recorded_progress is None else st.recorded_progress,
                "turn_format_rewards": list(st.format_rewards), "env_steps": env.env_step, "planner_steps": st.planner_steps,
                "invalid_actions": env.num_invalid, "output_errors": st.planner_output_error, "truncated": truncated}


def episode_stats(samples: Sequence[Sample]) -> Dict[str, float]:
    """Means over trajectories, for the online metrics."""
    eps = [s.episode for s in samples if s.episode]
    if not eps:
        return {}
    n = len(eps)
    return {"online/success_rate": sum(e["success"] for e in eps) / n, "online/progress": sum(e["progress"] for e in eps) / n,
            "online/env_steps": sum(e["env_steps"] for e in eps) / n, "online/planner_turns": sum(e["planner_steps"] for e in eps) / n,
            "online/truncated": sum(bool(e["truncated"]) for e in eps) / n}
