"""`python bench/run_all.py --smoke`: every section of `make bench` at tiny sizes, so the benchmark cannot rot
unnoticed (a KeyError after the sync section once made `make bench` exit 1). Checks what each section printed,
and (fast) the bench's own helpers: the zero-cost engine and the TRL cases."""

import json
import math
import os
import subprocess
import sys
import time

import pytest

from tests.conftest import ROOT

SECTIONS = ["scoring", "orchestration", "overhead", "scaling", "filter", "learner", "prefix", "eval_cache", "engine", "batching", "sync", "async", "online"]


def _smoke(tmp_path, *only):
    out = tmp_path / "bench.json"
    env = dict(os.environ, RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER="0", DS_ACCELERATOR="cpu", TOKENIZERS_PARALLELISM="false")
    p = subprocess.run([sys.executable, "bench/run_all.py", "--smoke", "--json", str(out), "--only", *only], cwd=ROOT, env=env,
                       capture_output=True, text=True, timeout=1200)
    assert p.returncode == 0, (p.stdout[-3000:], p.stderr[-3000:])
    res = json.loads(out.read_text())
    assert res["smoke"] is True and res["sections"] == list(only)
    for r in res["rows"]:  # every row is a number and was printed
        assert isinstance(r["value"], (int, float)) and math.isfinite(r["value"]), r
        assert r["what"] in p.stdout, r
    return res, {s: [r for r in res["rows"] if r["section"] == s] for s in only}


def _value(rows, what):
    hits = [r["value"] for r in rows if r["what"] == what]
    assert len(hits) == 1, (what, [r["what"] for r in rows])
    return hits[0]


@pytest.mark.ray
@pytest.mark.slow
@pytest.mark.long
def test_every_section_prints_finite_rows(tmp_path):
    res, by = _smoke(tmp_path, *SECTIONS)
    assert not res["skipped"]
    for s in SECTIONS:
        assert by[s], f"section {s} printed no rows"
    assert _value(by["scoring"], "score_response, realistic plans (n=200)") > 100  # responses/s
    # zero-cost engines: a sample costs the framework well under a second, and its parts are not larger than the whole
    per = _value(by["overhead"], "round per sample, zero-cost engines")
    assert 0 < per < 1e6
    assert 0 <= _value(by["overhead"], "  of it: serialize + deserialize, one hop") < per
    for what in ("round outside engine compute (0.1s/call)", "step outside model compute (0.1s/call)"):
        assert 0 <= _value(by["overhead"], what) < 1
    # scaling: barrier and stream rows per engine count (each mode's 1-engine rate is its own linear baseline), and
    # the ideal makespan is a lower bound of the measured one
    for mode in ("barrier", "stream"):
        assert _value(by["scaling"], f" 1 engines, {mode}: throughput / linear") == pytest.approx(1.0)
        assert all(_value(by["scaling"], f"{n:>2} engines, {mode}: makespan / ideal") > 0.9 for n in (1, 4))
    assert len(by["scaling"]) == 9
    assert _value(by["eval_cache"], "greedy batch, static + grouped-head (the hf engine)") > 0 and len(by["eval_cache"]) == 3
    assert "same tokens: True" in by["eval_cache"][0]["note"]
    # the engine's three arms on both prompt lengths, each against one request per call
    assert {r["what"] for r in by["engine"]} == {f"{c}: {a}, samples/s" for c in ("short", "long")
                                                 for a in ("per request", "one call, sdpa", "one call, grouped-head")}
    # vllm-cpu: embrl's two dispatches against vLLM's offline generate, both prompt sets, every round fully counted
    assert {r["what"] for r in by["batching"]} == {f"{c}: {w}" for c in ("long", "short") for w in (
        "vLLM offline LLM.generate", "embrl, micro-batches of 2, one call at a time (before)", "embrl, the round's share in one call (now)")}
    assert all(r["value"] > 0 for r in by["batching"])
    # the async section's step/accuracy rows survive steps that generated nothing
    assert {r["what"] for r in by["async"]} >= {"seconds per step, sync", "seconds per step, async", "seconds per step, async, max_staleness=2"}
    waste = {r["what"].split(", ", 1)[1]: r["value"] for r in by["filter"] if r["what"].startswith("generated/trained samples, ")}
    assert set(waste) == {"paper (whole groups)", "partial_group=2, feasible", "partial_group=2, prefix",
                          "partial_group=2, history"}
    assert all(v >= 1 for v in waste.values())
    # these bounds drop only groups without a spread, which 2 of 4 samples cannot decide: the exact rule changes nothing
    assert waste["partial_group=2, feasible"] == waste["paper (whole groups)"]
    # online: whole episodes were played, and the env workers' time splits between environment and engines
    assert _value(by["online"], "episodes/s (generation rounds)") > 0 and _value(by["online"], "planner turns per episode") >= 1
    assert 0 < _value(by["online"], "env-worker time in the environment") < 1


@pytest.mark.ray
@pytest.mark.slow
@pytest.mark.long
def test_trl_section(tmp_path):
    pytest.importorskip("trl", reason="trl not installed (the `bench` extra): the TRL side by side cannot run")
    res, by = _smoke(tmp_path, "trl")
    assert not res["skipped"]
    tables = {r["table"] for r in by["trl"]}
    assert tables == {"trl long", "trl short"}
    for t in tables:
        rows = [r for r in by["trl"] if r["table"] == t]
        ratio = _value(rows, "embrl (sync) / TRL, medians")
        trl_sps = [r["value"] for r in rows if r["what"].startswith("TRL ") and r["what"].endswith("samples/s")]
        assert len(trl_sps) == 1 and ratio == pytest.approx(_value(rows, "embrl (sync), samples/s") / trl_sps[0])
        phases = {r["what"].split(": ")[1]: r["value"] for r in rows if r["what"].startswith("embrl sync s/step: ")}
        assert set(phases) == {"generate", "score", "logprobs", "train", "sync", "driver"} and all(v >= 0 for v in phases.values())
        assert phases["score"] <= phases["generate"]  # scoring is a part of the generation phase
        passed = {r["what"].split(": ")[1]: r["value"] for r in rows if r["what"].startswith("embrl sync, old-logprob pass s/step: ")}
        assert passed["logprobs"] > phases["logprobs"]  # the pass is a forward; auto takes them from training's
        assert _value(rows, "embrl (sync, old-logprob pass) / TRL, medians") > 0
        trl_phases = {r["what"].split(": ")[1]: r["value"] for r in rows if r["what"].startswith("TRL s/step: ")}
        assert set(trl_phases) == {"generate", "score", "prepare", "train", "other"}
        assert trl_phases["generate"] > 0 and trl_phases["train"] > 0


def test_zero_cost_mock_answers_without_tokenizer_and_keeps_the_latency_model():
    from bench.zero_mock import ZeroCostMock
    from embrl.config import load_config
    from embrl.reward import RewardRules, load_action_map, score_response
    from embrl.samples import PromptRequest, SamplingParams

    mock = load_config(None, ["rollout.mock.latency_base_s=0.05", "rollout.mock.latency_per_token_s=0.0"]).rollout.mock
    eng = ZeroCostMock(mock, tokenizer=object())  # a tokenizer given is not used
    assert eng.tokenizer is None
    reqs = [PromptRequest((0, i), f"u{i}", "[]", ["find a apple"], 8, 100 + i) for i in range(2)]
    t = time.perf_counter()
    groups = eng.generate(reqs, SamplingParams(1.0, 1.0, -1, 40), engine_id=3)
    assert time.perf_counter() - t >= 0.05
    assert [len(g.samples) for g in groups] == [8, 8] and [g.uid for g in groups] == ["u0", "u1"]
    s = groups[0].samples
    assert all(len(x.response_ids) <= 40 and len(x.engine_logprobs) == len(x.response_ids) and x.engine_id == 3 for x in s)
    assert s[0].response_ids is not s[1].response_ids  # each sample carries its own ids, as a real answer would
    rewards = {score_response(x.response_text, x.label, load_action_map(), RewardRules()).reward for x in s}
    assert len(rewards) == 2  # the full plan and the cut one: groups have a spread for the filter and advantages


def test_trl_cases_and_short_prompt():
    from bench.trl_compare import cases, short_rows

    for smoke in (False, True):
        for c in cases(smoke):
            assert c.batch % c.micro == 0  # TRL's gradient accumulation = batch / micro must be whole
    full = {c.name: c for c in cases(False)}
    assert (full["short"].group, full["short"].prompts, full["short"].max_len, full["short"].steps, full["short"].runs) == (8, 16, 64, 8, 2)
    row = {"instruction": " Put a washed apple in the fridge. ", "history": ["find a apple", "pick up the apple"], "message": "x", "label": ["x"]}
    (out,) = short_rows([row])
    text = json.loads(out["message"])[0]["content"][-1]["text"]
    assert "Instruction: Put a washed apple in the fridge.\n" in text and "Done so far: find a apple, pick up the apple\n" in text
    assert len(text) < 400 and out["label"] == ["x"]
    (empty,) = short_rows([{**row, "history": []}])
    assert "Done so far: nothing yet" in json.loads(empty["message"])[0]["content"][-1]["text"]
