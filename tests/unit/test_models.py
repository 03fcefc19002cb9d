import subprocess
import sys

import pytest
import torch
from PIL import Image

from embrl.models.processor import chat_text, load_processor
from embrl.models.tiny import load_model
from tests.conftest import ROOT


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    out = {}
    for kind in ("qwen2", "qwen2_5_vl"):
        d = tmp_path_factory.mktemp(kind)
        p = subprocess.run([sys.executable, "-m", "launch.cli", "model", "tiny", "--kind", kind, "--out", str(d)], cwd=ROOT, capture_output=True, text=True)
        assert p.returncode == 0, p.stderr
        out[kind] = str(d)
    return out


def test_tiny_vl_loads_and_runs_a_forward_pass_with_an_image(built):
    from transformers import Qwen2_5_VLForConditionalGeneration

    model = Qwen2_5_VLForConditionalGeneration.from_pretrained(built["qwen2_5_vl"])
    proc = load_processor(built["qwen2_5_vl"])
    msgs = [{"role": "user", "content": [{"type": "image", "image": "x.png"}, {"type": "text", "text": "find a Apple"}]}]
    text = chat_text(proc.tokenizer, msgs)
    assert "<|vision_start|><|image_pad|><|vision_end|>" in text and text.endswith("<|im_start|>assistant\n")
    batch = proc(text, [Image.new("RGB", (224, 224), (10, 200, 30))])
    n_pad = int((batch["input_ids"] == model.config.image_token_id).sum())
    assert n_pad == int(batch["image_grid_thw"].prod()) // 4 > 0
    out = model(**batch)
    assert out.logits.shape == (1, batch["input_ids"].shape[1], model.config.text_config.vocab_size)
    assert torch.isfinite(out.logits).all()


def test_tiny_text_model_loads_with_transformers_and_head_dim_fits_vllm(built):
    from transformers import AutoModelForCausalLM, AutoTokenizer

    model = AutoModelForCausalLM.from_pretrained(built["qwen2"])
    tok = AutoTokenizer.from_pretrained(built["qwen2"])
    ids = tok("goto dresser, pickup alarmclock", return_tensors="pt")
    assert model(**ids).logits.shape[-1] == model.config.vocab_size
    assert model.config.hidden_size // model.config.num_attention_heads >= 32
    # the tokenizer knows the action vocabulary compactly (it was trained on it)
    assert len(tok("goto dresser")["input_ids"]) <= 3
    assert tok.convert_tokens_to_ids("<|im_end|>") == model.generation_config.eos_token_id


def test_load_model_dispatches_on_the_checkpoint_kind(built):
    assert type(load_model(built["qwen2_5_vl"])).__name__ == "Qwen2_5_VLForConditionalGeneration"
    assert type(load_model(built["qwen2"])).__name__ == "Qwen2ForCausalLM"


def test_head_dim_below_32_is_refused(tmp_path):
    p = subprocess.run([sys.executable, "-m", "launch.cli", "model", "tiny", "--kind", "qwen2", "--out", str(tmp_path), "model.tiny.num_attention_heads=8"],
                       cwd=ROOT, capture_output=True, text=True)
    assert p.returncode != 0 and "head_dim" in p.stderr


def test_hf_engine_prefills_a_groups_prompt_once_with_the_same_samples(built):
    import json

    from embrl.config import load_config
    from embrl.rollout.hf import HFBackend
    from embrl.rollout.types import PromptRequest, SamplingParams

    msg = json.dumps([{"role": "user", "content": "## The available actions: find a Apple, pick up the Apple. ## Now the human instruction is: "
                                                 "put an apple on the table"}])
    params = SamplingParams(temperature=1.0, max_new_tokens=12)
    groups = []
    for share in (False, True):
        eng = HFBackend(built["qwen2"], load_config(None).model, share_prompt=share)
        calls = []
        hook = eng.model.register_forward_pre_hook(lambda m, a, kw: calls.append(kw["input_ids"].shape), with_kwargs=True)
        groups.append(eng.generate([PromptRequest((0,), "u0", msg, [], 4, 7)], params, 0)[0])
        hook.remove()
        prefill_rows = max(c[0] * c[1] for c in calls)
        assert prefill_rows == (len(groups[-1].samples[0].prompt_ids) - 1 if share else 4 * len(groups[-1].samples[0].prompt_ids))
    plain, shared = groups
    assert [s.response_ids for s in shared.samples] == [s.response_ids for s in plain.samples]
    for a, b in zip(plain.samples, shared.samples):
        assert a.prompt_ids == b.prompt_ids and a.engine_logprobs == pytest.approx(b.engine_logprobs, abs=1e-4)
