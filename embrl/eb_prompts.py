"""EmbodiedBench's planner prompt (vlm_planner.py `process_prompt`, no chat history), built from the benchmark's
own system prompt and in-context examples, which the user gives as files (embrl does not ship them)."""

from __future__ import annotations

import os
from dataclasses import dataclass
from typing import List, Optional, Sequence

from embrl.errors import ConfigError
from embrl.safe_io import read_json

SYSTEM_PROMPT = "eb_alfred_system_prompt.txt"
EXAMPLES = "eb_alfred_examples.json"
LONG_HORIZON_EXAMPLES = "eb_alfred_long_horizon_examples.json"


# EmbodiedBench's planner_config/generation_guide.py, keys in its order: `vlm_generation_guide` for a vision model,
# `llm_generation_guide` (no visual_state_description) for a language-only one (remote_model.py 95-110 `_call_local`).
# Its "description" fields are left out: a grammar built from the schema does not depend on them.
_STEP = {"type": "object", "properties": {"action_id": {"type": "integer"}, "action_name": {"type": "string"}},
         "required": ["action_id", "action_name"]}
PLAN_SCHEMA = {
    "type": "object",
    "properties": {
        "visual_state_description": {"type": "string"},
        "reasoning_and_reflection": {"type": "string"},
        "language_plan": {"type": "string"},
        "executable_plan": {"type": "array", "items": _STEP},
    },
    "required": ["visual_state_description", "reasoning_and_reflection", "language_plan", "executable_plan"],
}
TEXT_PLAN_SCHEMA = {
    "type": "object",
    "properties": {k: v for k, v in PLAN_SCHEMA["properties"].items() if k != "visual_state_description"},
    "required": PLAN_SCHEMA["required"][1:],
}


def plan_schema(vision: bool) -> dict:
    return PLAN_SCHEMA if vision else TEXT_PLAN_SCHEMA


@dataclass(frozen=True)
class PromptFiles:
    system_prompt: str  # three `{}` slots: max action id, action list, examples
    examples: List[str]
    long_horizon_examples: List[str]

    def examples_for(self, subset: str) -> List[str]:
        return self.long_horizon_examples if subset == "long_horizon" else self.examples


def load_prompt_files(folder: str, key: str = "eval.prompt_dir") -> PromptFiles:
    def need(name: str) -> str:
        path = os.path.join(folder, name)
        if not os.path.isfile(path):
            raise ConfigError(f"'{key}' ({folder}) has no {name}: give the folder of EmbodiedBench's EB-ALFRED prompt files")
        return path

    system = _system_prompt(need(SYSTEM_PROMPT))
    return PromptFiles(system, _examples(need(EXAMPLES)), _examples(need(LONG_HORIZON_EXAMPLES)))


def _system_prompt(path: str) -> str:
    with open(path) as f:
        system = f.read()
    if system.count("{}") != 3:
        raise ConfigError(f"{path}: expected three '{{}}' slots (max id, actions, examples), found {system.count('{}')}")
    return system


def _examples(path: str) -> List[str]:
    data = read_json(path, ConfigError)
    if not isinstance(data, list) or not all(isinstance(x, str) for x in data):
        raise ConfigError(f"{path}: expected a JSON list of example strings")
    return data


HABITAT_SYSTEM_PROMPT = "eb_habitat_system_prompt.txt"
HABITAT_EXAMPLES = "habitat_examples.json"


def load_habitat_prompt_files(folder: str, key: str = "eval.habitat_src") -> PromptFiles:
    """EB-Habitat's prompt (eb_habitat_evaluator.py 7-22, 68: the same VLMPlanner with habitat_system_prompt and
    habitat_examples.json, one examples file for every set)."""
    path = os.path.join(folder, HABITAT_SYSTEM_PROMPT)
    if not os.path.isfile(path):
        raise ConfigError(f"'{key}' ({folder}) has no {HABITAT_SYSTEM_PROMPT}: eval.protocol=embodiedbench prompts a model "
                          "with EmbodiedBench's EB-Habitat system prompt")
    epath = os.path.join(folder, HABITAT_EXAMPLES)
    examples = _examples(epath) if os.path.isfile(epath) else []  # none: as load_habitat, no examples
    return PromptFiles(_system_prompt(path), examples, examples)


def training_prompt_files(d) -> Optional[PromptFiles]:
    """The prompt files SFT and RFT rows are rendered with (`data.prompt_dir`, under data.protocol=embodiedbench)."""
    if d.protocol != "embodiedbench" or not d.prompt_dir:
        return None
    return load_prompt_files(d.prompt_dir, "data.prompt_dir")


def action_list(actions: Sequence[str]) -> str:
    return ", ".join(f"\naction id {i}: {a}" for i, a in enumerate(actions))


def system_part(system_prompt: str, actions: Sequence[str], examples: Sequence[str], n_shot: int, instruction: str,
                replan: bool = False) -> str:
    # a replan's example headers have two spaces before the number (vlm_planner.py 76; the first call's, line 51, one)
    head = "## Task Execution Example  " if replan else "## Task Execution Example "
    shots = "\n\n".join(f"{head}{i}: \n {x}" for i, x in enumerate(list(examples)[:n_shot])) if n_shot >= 1 else ""
    return system_prompt.format(len(actions) - 1, action_list(actions), shots) + f"\n\n## Now the human instruction is: {instruction}."


def eb_prompt(system_prompt: str, actions: Sequence[str], examples: Sequence[str], instruction: str, history: Sequence[dict],
              vision: bool, n_shot: int = 10) -> str:
    """history: the executed steps, each with action_id, action_name, env_feedback (parse failures add none)."""
    instruction = instruction.rstrip(".")
    n = len(actions) - 1
    prompt = system_part(system_prompt, actions, examples, n_shot, instruction, replan=bool(history))
    if not history:
        seen = "describe current visual state from the image, " if vision else ""
        return prompt + (f" You are supposed to output in json. You need to {seen}output your reasoning steps and plan. "
                         f"At the end, output the action id (0 ~ {n}) from the available actions to excute.")
    prompt += "\n\n The action history:"
    for i, h in enumerate(history):
        prompt += f"\nStep {i}, action id {h['action_id']}, {h['action_name']}, env feedback: {h['env_feedback']}"
    if vision:
        return prompt + (f"\n\n Considering the above interaction history and the current image state, to achieve the human instruction: "
                         f"'{instruction}', you are supposed to output in json. You need to describe current visual state from the image, "
                         "summarize interaction history and environment feedback and reason why the last action or plan failed and did "
                         "not finish the task, output your new plan to achieve the goal from current state. At the end, output the "
                         f"excutable plan with action ids(0 ~ {n}) from the available actions.")
    return prompt + (f"\n\n Considering the above interaction history, to achieve the human instruction: '{instruction}', you are "
                     "supposed to output in json. You need to summarize interaction history and environment feedback and reason why "
                     "the last action or plan failed and did not finish the task, output your new plan to achieve the goal from "
                     f"current state. At the end, output the excutable plan with action ids(0 ~ {n}) from the available actions.")
