"""eval.guided_json: the hf engine decodes under a JSON schema (xgrammar's logits processor)."""

import json
import subprocess
import sys

import pytest

from embrl.config import load_config
from embrl.eb_prompts import PLAN_SCHEMA
from embrl.rollout.hf import HFBackend
from embrl.samples import PromptRequest, SamplingParams
from tests.conftest import ROOT

pytest.importorskip("xgrammar")


@pytest.fixture(scope="module")
def backend(tmp_path_factory):
    model = tmp_path_factory.mktemp("guided") / "m"
    subprocess.run([sys.executable, "-m", "launch.cli", "model", "tiny", "--kind", "qwen2", "--out", str(model)], cwd=ROOT, check=True,
                   capture_output=True)
    return HFBackend(str(model), load_config(None, [f"model.path={model}"]).model, "cpu")


def _texts(backend, schema, n=3, tokens=40):
    msg = json.dumps([{"role": "user", "content": [{"type": "text", "text": "plan the task"}]}])
    reqs = [PromptRequest((i,), f"k{i}", msg, [], 1, i) for i in range(n)]
    return [g.samples[0].response_text for g in backend.generate(reqs, SamplingParams(0.0, 1.0, -1, tokens, schema), 0)]


def test_guided_decoding_follows_the_schema_where_free_decoding_does_not(backend):
    schema = {"type": "object", "properties": {"action_id": {"enum": [3, 7]}, "done": {"type": "boolean"}}, "required": ["action_id", "done"]}
    free = _texts(backend, None)
    assert not any(t.strip().startswith("{") for t in free)  # the untrained model writes no JSON by itself
    for t in _texts(backend, schema):
        obj = json.loads(t)
        assert list(obj) == ["action_id", "done"] and obj["action_id"] in (3, 7) and isinstance(obj["done"], bool)


def test_guided_plan_schema_starts_with_the_first_key(backend):
    # an untrained model never closes its strings within budget, but every prefix is the schema's, in its key order
    for t in _texts(backend, PLAN_SCHEMA, n=2, tokens=16):
        assert t.startswith('{"visual_state_description": "')
    assert load_config(None, ["eval.guided_json=true"]).eval.guided_json is True
