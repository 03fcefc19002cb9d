"""The EmbodiedBench protocol, batched over many episodes: each round the planner sees the instruction, the current
image and the history of (action, feedback); its plan runs in order until an action fails or the episode ends;
then it replans. Limits: 30 environment steps, 10 invalid actions.

Two readings of the details (`eval.protocol`): "embodiedbench" (EB_ALFRED_PROTOCOL.md: ids only, plain JSON; an
unreadable plan costs one invalid action and one output error and the planner is asked again; an empty plan ends
the episode; both endings record progress 0) and "embrl_v0" (embrl's earlier one: names recover actions, code
fences are unwrapped, an empty or unreadable plan ends the episode). The loop is domain-free: an env with
action_space, step(id), num_invalid / max_invalid, success and progress, and a prompt builder per episode."""

from __future__ import annotations

import json
import os
import time
from dataclasses import dataclass, field
from typing import Any, Callable, Dict, List, Optional, Sequence, Union

from embrl.actions import ActionSpace
from embrl.evaluation.stats import bootstrap_mean_ci, wilson
from embrl.filenames import safe_filename
from embrl.plan import is_int_id, parse_response, plan_items
from embrl.prompts import eval_prompt, prompt_action_ids, user_message
from embrl.reward import RewardRules, score_response

_RULES = RewardRules()  # the paper's format reward: 0.5 for a well-formed plan of known actions


@dataclass
class EpisodeState:
    key: str
    subset: str
    episode: Any  # has uid, instruction, task_type (and expert_actions for the expert policy)
    env: Any
    image_dir: Optional[str]
    examples: Sequence[str] = ()
    with_image: bool = True
    history: List[Dict[str, Any]] = field(default_factory=list)
    planner_steps: int = 0
    planner_output_error: int = 0
    done: bool = False
    info: Dict[str, Any] = field(default_factory=dict)
    outputs: List[str] = field(default_factory=list)
    format_rewards: List[float] = field(default_factory=list)  # of each planner output, under the scene's action space
    started: float = field(default_factory=time.time)
    template: str = "eb_alfred"  # the prompt template of the episode's domain (eb_alfred | eb_habitat)
    protocol: str = "embrl_v0"
    prompt_fn: Optional[Callable[["EpisodeState"], str]] = None  # the domain's prompt; None: embrl_v0's template
    prompt_actions: str = "all"  # data.prompt_actions: the SFT and RFT prompts' action list, for embrl_v0's EB-ALFRED prompt
    list_order: str = "id_first"  # data.action_list_order of that list
    empty_plan: int = 0
    recorded_progress: Optional[float] = None  # EmbodiedBench records 0 for episodes its planner ended
    record_calls: Optional[int] = 0  # eval.record_calls: how many planner calls to keep (None: all)
    calls: List[Dict[str, Any]] = field(default_factory=list)  # the kept calls: the message sent, the raw output
    last_message: Optional[str] = None  # what message() returned last: the prompt of the call being answered

    def message(self) -> str:
        if self.prompt_fn is not None:
            text = self.prompt_fn(self)
        else:
            only = prompt_action_ids(self.env, self.prompt_actions) if self.template == "eb_alfred" else None
            text = eval_prompt(self.template, self.episode.instruction, self.env.action_space,
                               [{"action_id": h["action_id"], "action_name": h["action_name"], "env_feedback": h["env_feedback"]}
                                for h in self.history], self.examples, only_ids=only, list_order=self.list_order)
        image = None
        if self.with_image and self.image_dir:
            # the key holds the subset's name, from the user's splits file: one safe file name under image_dir
            image = os.path.join(self.image_dir, safe_filename(f"{self.key.replace('/', '_')}_{self.planner_steps}") + ".png")
            self.env.observation()["image"].save(image)
        self.last_message = json.dumps(user_message(text, image))
        return self.last_message


def plan_actions(text: str, space: ActionSpace) -> Optional[List[Any]]:
    """Action ids (or unknown names, which the env reports invalid); None when no plan can be read."""
    parsed = parse_response(text, strip_code_fence=True)
    items = plan_items(parsed.obj)
    if not items:
        return None
    out = []
    for it in items:
        if isinstance(it, dict) and is_int_id(it.get("action_id")) and 0 <= it["action_id"] < len(space):
            out.append(it["action_id"])
        elif isinstance(it, dict) and isinstance(it.get("action_name"), str):
            out.append(it["action_name"])
        else:
            out.append(str(it))
    return out


EMPTY_PLAN = "empty"
UNREADABLE = "unreadable"  # an output error: no JSON object, no executable_plan list, an item without an integer id
BAD_FIRST_ID = "bad_first_id"  # the first id is out of range: an invalid action, but the output itself was read


def plan_ids(text: str, n_actions: int) -> Union[List[int], str]:
    """EmbodiedBench's json_to_action: plain json.loads (no fence unwrapping), ids only (action_name is ignored), a
    later id out of range cuts the plan before it."""
    parsed = parse_response(text, strip_code_fence=False)
    items = plan_items(parsed.obj)
    if items is None or not all(isinstance(it, dict) and is_int_id(it.get("action_id")) for it in items):
        return UNREADABLE
    ids = [it["action_id"] for it in items]
    if not ids:
        return EMPTY_PLAN
    for i, a in enumerate(ids):
        if not 0 <= a < n_actions:
            return BAD_FIRST_ID if i == 0 else ids[:i]
    return ids


def _step_embodiedbench(st: EpisodeState, text: str) -> None:
    # output errors as EmbodiedBench's planner counts them (output_json_error: only where json_to_action raises), so a
    # first id out of range is an invalid action but no output error
    ids = plan_ids(text, len(st.env.action_space))
    if ids == EMPTY_PLAN:
        st.empty_plan = 1
        st.done = True
        st.recorded_progress = 0.0
        return
    if isinstance(ids, str):  # no step is taken and nothing enters the history: the planner is asked again
        st.planner_output_error += ids == UNREADABLE
        st.env.num_invalid += 1
        if st.env.num_invalid >= st.env.max_invalid:
            st.env.done = st.done = True
            st.recorded_progress = 0.0
        return
    execute_plan(st, ids)


def execute_plan(st: EpisodeState, actions: List[Any]) -> None:
    for a in actions:
        _, _, done, info = st.env.step(a)
        st.history.append({"action_id": info["action_id"], "action_name": info["action_description"] or str(a),
                           "env_feedback": info["env_feedback"], "success": bool(info["last_action_success"])})
        st.info = info
        if done:
            st.done = True
            return
        if not info["last_action_success"]:
            return  # replan after a failed action


def run_protocol(states: List[EpisodeState], policy: Any, max_planner_steps: int = 30) -> None:
    """Advances every episode until it ends; one batched planner call per round serves all live episodes."""
    while True:
        live = [s for s in states if not s.done]
        if not live:
            return
        outputs = policy.plan(live)
        for st, text in zip(live, outputs):
            step_once(st, text, max_planner_steps)


def step_once(st: EpisodeState, text: str, max_planner_steps: int = 30) -> None:
    """One planner output applied to one episode (evaluation and online RFT share it): its format reward, then the
    plan executed until an action fails or the episode ends."""
    st.planner_steps += 1
    st.outputs.append(text)
    if st.record_calls is None or st.planner_steps <= st.record_calls:
        # exactly what was sent (None for a policy that reads no prompt: expert, random) and what came back
        st.calls.append({"call": st.planner_steps, "message": None if st.last_message is None else json.loads(st.last_message),
                         "output": text})
    st.last_message = None
    st.format_rewards.append(score_response(text, [], st.env.action_space.as_map(), _RULES).format_reward)
    if st.protocol == "embodiedbench":
        _step_embodiedbench(st, text)
        return
    actions = plan_actions(text, st.env.action_space)
    if not actions:
        st.planner_output_error += 1
        st.done = True  # an empty plan ends the episode
        return
    execute_plan(st, actions)
    if st.planner_steps >= max_planner_steps:
        st.done = True


def episode_record(st: EpisodeState) -> Dict[str, Any]:
    """In the shape of EmbodiedBench's per-episode results."""
    env = st.env
    progress = float(env.progress) if st.recorded_progress is None else st.recorded_progress
    return {
        "task": st.episode.uid, "subset": st.subset, "index": int(st.key.rsplit("/", 1)[1]), "instruction": st.episode.instruction, "task_type": st.episode.task_type,
        "protocol": st.protocol, "task_success": float(env.success), "task_progress": progress, "num_steps": env.env_step,
        "planner_steps": st.planner_steps, "planner_output_error": st.planner_output_error, "empty_plan": st.empty_plan,
        "num_invalid_actions": env.num_invalid, "num_invalid_action_ratio": env.num_invalid / env.env_step if env.env_step else 0.0,
        "episode_elapsed_seconds": time.time() - st.started,
        "trajectory": st.history, "last_output": st.outputs[-1] if st.outputs else "", "format_rewards": st.format_rewards,
    }


def _output_quality(format_rewards: List[float], outputs: int, unreadable: int) -> Dict[str, float]:
    """How well-formed the planner's outputs were: the fraction from which a plan could be read, and the mean
    format reward (0.5 = a JSON object with all four keys and a plan of known actions)."""
    return {"parseable_fraction": (outputs - unreadable) / outputs if outputs else 0.0,
            "format_reward_mean": sum(format_rewards) / len(format_rewards) if format_rewards else 0.0}


def _invalid_ratio(r: Dict[str, Any]) -> float:
    """EmbodiedBench's num_invalid_action_ratio: 0 for an episode without an environment step."""
    return r["num_invalid_actions"] / r["num_steps"] if r["num_steps"] else 0.0


def _intervals(rs: List[Dict[str, Any]]) -> Dict[str, Optional[List[float]]]:
    """95% intervals of a subset's rates, so that a table of tens of episodes shows how little its third decimal
    means: Wilson for success (a count of 0/1 outcomes), a seeded bootstrap over the episodes for progress (a
    fraction per episode). Lists, as JSON keeps them."""
    success = wilson(sum(r["task_success"] for r in rs), len(rs))
    progress = bootstrap_mean_ci([r["task_progress"] for r in rs])
    return {"success_ci": list(success) if success else None, "progress_ci": list(progress) if progress else None}


def summarize(records: List[Dict[str, Any]]) -> Dict[str, Dict[str, float]]:
    by: Dict[str, List[Dict[str, Any]]] = {}
    for r in records:
        by.setdefault(r["subset"], []).append(r)
    out = {}
    for name, rs in list(by.items()) + ([("all", records)] if len(by) > 1 else []):
        n = len(rs)
        steps = sum(r["num_steps"] for r in rs)
        eb = all(r.get("protocol") == "embodiedbench" for r in rs)
        out[name] = {
            "episodes": n,
            "success_rate": sum(r["task_success"] for r in rs) / n,
            "progress_rate": sum(r["task_progress"] for r in rs) / n,
            **_intervals(rs),
            "env_steps": steps / n,
            # EmbodiedBench: per episode, then averaged
            "invalid_action_ratio": (sum(_invalid_ratio(r) for r in rs) / n if eb else
                                     (sum(r["num_invalid_actions"] for r in rs) / steps) if steps else 0.0),
            "planner_output_errors": sum(r["planner_output_error"] for r in rs),
            "empty_plans": sum(r.get("empty_plan", 0) for r in rs),
            "planner_steps": sum(r["planner_steps"] for r in rs) / n,
            **_output_quality([x for r in rs for x in r.get("format_rewards", [])], sum(r["planner_steps"] for r in rs),
                              sum(r["planner_output_error"] for r in rs)),
        }
    return out
