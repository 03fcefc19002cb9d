"""`data.prompt_actions=scene` (a CPU option): the EB-ALFRED prompt lists only the actions of the episode's own
objects, with their ids unchanged, in SFT rows, RFT prompts and the embrl_v0 evaluation alike."""

import json
import re

import pytest

from embrl.config import ConfigError, load_config
from embrl.envs.episode import build_episode
from embrl.prompts import eval_prompt, prompt_action_ids
from tests.conftest import SUBSET_TRAIN


def _listed(prompt):
    return {int(i): a for i, a in re.findall(r"action id (\d+): ([^,\n]+)", prompt.split("## Guidelines")[0])}


def test_scene_list_keeps_every_expert_action_and_its_id_and_is_shorter():
    n_all = n_scene = 0
    for line in open(SUBSET_TRAIN).readlines()[::10]:
        ep = build_episode(json.loads(line))
        env = ep.make_env(render=False)
        space = env.action_space
        full, short = eval_prompt("eb_alfred", ep.instruction, space), eval_prompt("eb_alfred", ep.instruction, space,
                                                                                      only_ids=prompt_action_ids(env, "scene"))
        listed = _listed(short)
        assert all(space.name_of(i) == a for i, a in listed.items())  # the ids are the scene's own
        assert all(space.id_of(a) in listed for a in ep.expert_actions)  # every expert action is offered
        assert "put down the object in hand" in listed.values()
        assert f"(0 ~ {len(space) - 1})" in short  # the id range stays the space's
        assert prompt_action_ids(env, "all") is None and len(_listed(full)) == len(space)
        n_all, n_scene = n_all + len(space), n_scene + len(listed)
    assert n_scene < 0.6 * n_all


def test_sft_rft_and_evaluation_prompts_show_the_same_short_list(tmp_path):
    from embrl.data.rft_dataset import build_rft_samples
    from embrl.data.sft_expert import build_sft_expert
    from embrl.evaluation.protocol import EpisodeState

    src = tmp_path / "one.jsonl"
    src.write_text(open(SUBSET_TRAIN).readline())
    cfg = load_config(None, ["data.prompt_actions=scene", "data.action_space=eb_alfred", "data.prompt_template=eb_alfred",
                             "data.render_observations=false"])
    build_sft_expert(str(src), str(tmp_path / "sft"), cfg, progress=False)
    sft_prompt = json.loads(open(tmp_path / "sft" / "sft.jsonl").readline())["messages"][0]["content"]
    rows, _ = build_rft_samples(str(src), cfg, progress=False)
    ep = build_episode(json.loads(open(SUBSET_TRAIN).readline()))
    st = EpisodeState("base/0", "base", ep, ep.make_env(render=False), None, [], False, prompt_actions="scene")
    want = _listed(_text(st.message()))
    assert _listed(_text(rows[0]["message"])) == want == _listed(sft_prompt) and len(want) < 150


def _text(message_json):
    return json.loads(message_json)[0]["content"][-1]["text"]


def test_the_embodiedbench_protocol_refuses_the_short_list():
    from embrl.evaluation.runner import evaluate

    cfg = load_config(None, ["data.prompt_actions=scene", "eval.protocol=embodiedbench", "eval.policy=model"])
    with pytest.raises(ConfigError, match="prompt_actions"):
        evaluate(cfg)


def _listed_name_first(prompt):
    return {int(i): a for a, i in re.findall(r"(?:, |are: )([^,\n:]+): action id (\d+)", prompt.split("## Guidelines")[0])}


def test_name_first_list_shows_the_same_actions_and_ids_with_each_name_before_its_id(tmp_path):
    """`data.action_list_order=name_first`: 'find a CD: action id 6', the same actions and ids as the id-first list, in
    SFT rows, eb_alfred RFT prompts and the embrl_v0 evaluation alike; the rest of the prompt is unchanged."""
    from embrl.data.rft_dataset import build_rft_samples
    from embrl.data.sft_expert import build_sft_expert
    from embrl.evaluation.protocol import EpisodeState

    ep = build_episode(json.loads(open(SUBSET_TRAIN).readline()))
    env = ep.make_env(render=False)
    only = prompt_action_ids(env, "scene")
    ids_first = eval_prompt("eb_alfred", ep.instruction, env.action_space, only_ids=only)
    names_first = eval_prompt("eb_alfred", ep.instruction, env.action_space, only_ids=only, list_order="name_first")
    assert _listed_name_first(names_first) == _listed(ids_first) and len(_listed(ids_first)) == len(only)
    assert not _listed(names_first)  # no line is written id first
    head, tail = ids_first.split("action names are: ")[0], ids_first.split("\n\n## Guidelines")[1]
    assert names_first.startswith(head) and names_first.endswith(tail)
    with pytest.raises(ValueError, match="action_list_order"):
        env.action_space.numbered(order="by_id")

    src = tmp_path / "one.jsonl"
    src.write_text(open(SUBSET_TRAIN).readline())
    cfg = load_config(None, ["data.prompt_actions=scene", "data.action_list_order=name_first", "data.action_space=eb_alfred",
                             "data.prompt_template=eb_alfred", "data.render_observations=false"])
    build_sft_expert(str(src), str(tmp_path / "sft"), cfg, progress=False)
    sft_prompt = json.loads(open(tmp_path / "sft" / "sft.jsonl").readline())["messages"][0]["content"]
    rows, _ = build_rft_samples(str(src), cfg, progress=False)
    st = EpisodeState("base/0", "base", ep, env, None, [], False, prompt_actions="scene", list_order="name_first")
    assert _text(st.message()) == names_first == sft_prompt == _text(rows[0]["message"])


def test_the_embodiedbench_prompt_refuses_the_name_first_list(tmp_path):
    from embrl.evaluation.runner import evaluate
    from tests.unit.test_eval import write_prompt_files

    cfg = load_config(None, ["data.action_list_order=name_first", "eval.protocol=embodiedbench", "eval.policy=model"])
    with pytest.raises(ConfigError, match="action_list_order"):
        evaluate(cfg)
    p = write_prompt_files(tmp_path / "p")
    with pytest.raises(ConfigError, match="'data.action_list_order'=name_first"):
        load_config(None, ["data.protocol=embodiedbench", f"data.prompt_dir={p}", "data.action_list_order=name_first"])
    with pytest.raises(ConfigError, match="data.action_list_order"):
        load_config(None, ["data.action_list_order=last"])
