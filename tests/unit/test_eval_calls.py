"""`eval.record_calls` (issue 47 item 7): every planner call's exact message and raw output under
eval.out/calls/<subset>/<index>__<task>.jsonl, so an episode can be replayed, or diffed against another evaluator."""

import json
import os

import pytest

from embrl.config import ConfigError, load_config
from embrl.evaluation.policies import ExpertPolicy
from embrl.evaluation.runner import evaluate
from tests.conftest import SUBSET_VALID


class Reader:
    """Reads each prompt as a model would; answers `first` on each episode's first call, then the expert's plan."""

    name = "reader"

    def __init__(self, first="no json here"):
        self.first, self.expert = first, ExpertPolicy()

    def plan(self, states):
        for st in states:
            st.message()
        return [self.first if st.planner_steps == 0 else self.expert.plan([st])[0] for st in states]


class Replay:
    """Answers each call with the output recorded for it: replaying an evaluation from its calls."""

    name = "replay"

    def __init__(self, calls_dir):
        self.outputs = {}
        for sub in os.listdir(calls_dir):
            for f in os.listdir(os.path.join(calls_dir, sub)):
                with open(os.path.join(calls_dir, sub, f)) as fh:
                    self.outputs[(sub, int(f.split("__")[0]))] = [json.loads(line)["output"] for line in fh]

    def plan(self, states):
        for st in states:
            st.message()
        return [self.outputs[(st.subset, int(st.key.rsplit("/", 1)[1]))][st.planner_steps] for st in states]


def _eval(tmp_path, name, policy, record="null", protocol="embodiedbench", n=3):
    out = tmp_path / name
    cfg = load_config(None, [f"eval.src={SUBSET_VALID}", f"eval.out={out}", f"eval.max_episodes={n}", f"eval.protocol={protocol}",
                             f"eval.record_calls={record}"])
    evaluate(cfg, policy=policy)
    episodes = {f: json.load(open(out / "episodes" / "base" / f)) for f in sorted(os.listdir(out / "episodes" / "base"))}
    calls_dir = out / "calls" / "base"
    calls = {f: [json.loads(line) for line in open(calls_dir / f)] for f in sorted(os.listdir(calls_dir))} if calls_dir.exists() else {}
    return out, episodes, calls


def _comparable(record):
    return {k: v for k, v in record.items() if k != "episode_elapsed_seconds"}


def test_parity_every_call_is_recorded_with_its_exact_prompt_and_output(tmp_path):
    """What EmbodiedBench's VLMPlanner.act sends (vlm_planner.py 184-194: one user message, no chat history, the
    prompt of process_prompt) and returns (its raw output, 232), kept per call (issue 47 item 7)."""
    _, episodes, calls = _eval(tmp_path, "a", Reader())
    assert [f.replace(".jsonl", ".json") for f in calls] == list(episodes)
    for f, rec in episodes.items():
        got = calls[f.replace(".json", ".jsonl")]
        assert [c["call"] for c in got] == list(range(1, rec["planner_steps"] + 1)) and rec["planner_steps"] >= 2
        assert got[0]["output"] == "no json here" and got[-1]["output"] == rec["last_output"]
        msg = got[0]["message"]
        assert msg[0]["role"] == "user" and rec["instruction"].rstrip(".") in msg[0]["content"][-1]["text"]
        # EmbodiedBench: an unreadable output adds nothing to the history, so the next call's prompt is the same
        assert got[1]["message"] == got[0]["message"]
        if len(got) > 2:  # after a failed action the history line is in the next prompt
            assert got[2]["message"] != got[1]["message"]


def test_parity_a_replay_from_the_recorded_calls_gives_the_same_episodes_and_the_same_prompts(tmp_path):
    out, episodes, calls = _eval(tmp_path, "a", Reader())
    _, again, calls_again = _eval(tmp_path, "b", Replay(str(out / "calls")))
    assert {f: _comparable(r) for f, r in again.items()} == {f: _comparable(r) for f, r in episodes.items()}
    assert calls_again == calls  # the diff against the first evaluator's prompts is empty


def test_the_first_n_none_and_a_policy_without_prompts(tmp_path):
    _, episodes, calls = _eval(tmp_path, "one", Reader(), record="1")
    assert len(calls) == len(episodes) and all(len(c) == 1 and c[0]["call"] == 1 for c in calls.values())
    out, _, calls = _eval(tmp_path, "one", Reader(), record="0")  # the same eval.out: the earlier calls go too
    assert calls == {} and not any(os.scandir(out / "calls" / "base"))
    _, _, calls = _eval(tmp_path, "expert", ExpertPolicy(), protocol="embrl_v0")
    assert calls and all(c["message"] is None and c["output"] for cs in calls.values() for c in cs)


def test_a_negative_count_is_a_config_error_naming_the_key():
    with pytest.raises(ConfigError, match="eval.record_calls"):
        load_config(None, ["eval.record_calls=-1"])
