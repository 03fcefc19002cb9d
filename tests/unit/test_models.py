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
