"""Qwen2.5-VL image prompts run with M-RoPE (3-D positions) in every path, as vLLM samples them. transformers 5.x
computes those positions only when `mm_token_type_ids` is passed (modeling_qwen2_5_vl.py,
`compute_3d_position_ids`: `can_compute_mrope` needs it) and otherwise runs 1-D positions without a word: before
this, the learner, the reference, SFT and the hf engine scored image prompts with logits 0.008-0.014 away from the
model's (the rope offset is -12 for the tiny model's 16 image tokens, about -306 for a 512x512 frame)."""

import json

import pytest
import torch
from PIL import Image

from embrl.config import load_config
from embrl.learner.batching import collate, response_start
from embrl.learner.policy import LogProbModel
from embrl.learner.prefix import forward_logits
from embrl.loss import token_logprobs
from embrl.models.processor import IMAGE_PAD, load_processor
from embrl.models.tiny import build_tiny_model
from embrl.rollout.hf import HFBackend, prompt_inputs
from embrl.samples import PromptRequest, Sample, SamplingParams
from tests.conftest import SUBSET_TRAIN


@pytest.fixture(scope="module")
def vl(tmp_path_factory):
    root = tmp_path_factory.mktemp("mrope")
    build_tiny_model("qwen2_5_vl", str(root / "vl"), load_config(None).model.tiny, SUBSET_TRAIN)
    images = []
    for i, colour in enumerate([(200, 30, 30), (20, 160, 90)]):
        path = root / f"frame{i}.png"
        Image.new("RGB", (112, 112) if i == 0 else (84, 140), colour).save(path)
        images.append(str(path))
    return {"path": str(root / "vl"), "images": images}


def hf_processor(proc):
    """HF's own Qwen2_5_VLProcessor around embrl's tokenizer and image processor: its video processor needs
    torchvision, which the CPU machines must not install, so the class check of that one slot is skipped."""
    from transformers import Qwen2_5_VLProcessor, processing_utils

    check = processing_utils.ProcessorMixin.check_argument_for_proper_class
    processing_utils.ProcessorMixin.check_argument_for_proper_class = lambda self, name, arg: None
    try:
        return Qwen2_5_VLProcessor(image_processor=proc.image_processor, tokenizer=proc.tokenizer, video_processor=None)
    finally:
        processing_utils.ProcessorMixin.check_argument_for_proper_class = check


def _vision(n):
    return "".join(f"frame {i}: <|vision_start|>{IMAGE_PAD}<|vision_end|>\n" for i in range(n))


def test_the_processor_gives_what_hf_qwen2_5_vl_processor_gives(vl):
    proc = load_processor(vl["path"])
    text = _vision(2) + "Put a clean mug in the coffee machine."
    ours = proc(text, vl["images"])
    theirs = hf_processor(proc)(text=[text], images=[Image.open(p).convert("RGB") for p in vl["images"]], return_tensors="pt")
    assert set(ours) == set(theirs) == {"input_ids", "attention_mask", "pixel_values", "image_grid_thw", "mm_token_type_ids"}
    for k in ours:
        assert torch.equal(ours[k].to(theirs[k].dtype), theirs[k]), k
    assert int((ours["mm_token_type_ids"] == 1).sum()) == sum(int(g.prod()) // 4 for g in ours["image_grid_thw"])


def _image_sample(proc, images, text, response, index=0):
    text = _vision(len(images)) + text
    ids = proc(text, images)["input_ids"][0].tolist()
    s = Sample((0, index), f"u{index}", index, ids, response, "", [], 0, 0, [], list(images))
    s.response_text = text  # the prompt text, kept for the check against HF's processor
    return s


def test_the_learners_logprobs_of_image_samples_are_the_models_under_hf_processor_inputs(vl):
    """Two image samples of different lengths in one micro-batch (rows padded, the second image another size) and a
    text sample: each row's log-probs equal the model's on HF's inputs for that row alone."""
    ref = LogProbModel(vl["path"], load_config(None, ["model.kind=qwen2_5_vl"]).model, temperature=1.0)
    hf = hf_processor(ref.proc)
    s0 = _image_sample(ref.proc, vl["images"][:1], "Heat a potato.", [30, 41, 52, 63])
    s1 = _image_sample(ref.proc, vl["images"], "Put a clean mug in the coffee machine, then go to the sink.", [70, 81, 92])
    s2 = Sample((0, 2), "u2", 0, ref.proc.tokenizer("Find a mug.")["input_ids"], [33, 44], "", [], 0, 0, [])
    got = ref.logprobs([s0, s1, s2], micro_batch_size=3)
    for s, lp in zip([s0, s1], got):
        inputs = hf(text=[s.response_text], images=[Image.open(p).convert("RGB") for p in s.images], return_tensors="pt")
        assert inputs["input_ids"][0].tolist() == s.prompt_ids
        ids = torch.tensor([s.prompt_ids + s.response_ids])
        with torch.no_grad():
            logits = ref.model(input_ids=ids, pixel_values=inputs["pixel_values"], image_grid_thw=inputs["image_grid_thw"],
                               mm_token_type_ids=torch.cat([inputs["mm_token_type_ids"], torch.zeros((1, len(s.response_ids)), dtype=torch.long)], 1)).logits
        want = token_logprobs(logits[:, len(s.prompt_ids) - 1:-1], torch.tensor([s.response_ids]), 1.0, ref._banned_t())[0]
        assert torch.allclose(torch.tensor(lp), want, atol=1e-5), (lp, want.tolist())
    # and the 1-D positions this replaced give other numbers: the check above can fail
    batch = collate([s1], ref.proc, ref.pad_id)
    batch.pop("mm_token_type_ids")
    one_d = token_logprobs(forward_logits(ref.model, batch, "cpu", response_start([s1])), batch["input_ids"][:, response_start([s1]) + 1:], 1.0)
    assert (one_d[0, -len(s1.response_ids):] - torch.tensor(got[1])).abs().max() > 1e-4


def test_a_text_batch_after_an_image_batch_keeps_1d_positions_under_prefix_sharing(vl):
    """Qwen2.5-VL keeps the last image forward's rope offsets and adds them to any call that continues from a cache:
    the shared-prefix pass of a text batch would run at shifted positions."""
    ref = LogProbModel(vl["path"], load_config(None, ["model.kind=qwen2_5_vl"]).model, temperature=1.0, share_prefix=True)
    prefix = ref.proc.tokenizer("You are a household robot. " * 12)["input_ids"]
    texts = [Sample((0, i), "u", i, prefix + [40 + i], [50 + i, 60 + i], "", [], 0, 0, []) for i in range(3)]
    plain = LogProbModel(vl["path"], load_config(None, ["model.kind=qwen2_5_vl"]).model, temperature=1.0, share_prefix=False).logprobs(texts, 3)
    ref.logprobs([_image_sample(ref.proc, vl["images"][:1], "Heat a potato.", [30, 41])], 1)
    assert ref.model.model.rope_deltas is not None and int(ref.model.model.rope_deltas.min()) < 0  # what it leaves behind
    shared = ref.logprobs(texts, 3)
    assert max(abs(a - b) for x, y in zip(shared, plain) for a, b in zip(x, y)) < 1e-5


def test_hf_engine_logprobs_on_an_image_prompt_match_the_learner(vl):
    """`rollout/logprob_mismatch` for an image prompt: the hf engine samples with M-RoPE (generate computes the
    positions from mm_token_type_ids) and the learner scores with the same positions."""
    cfg = load_config(None, ["model.kind=qwen2_5_vl"])
    eng = HFBackend(vl["path"], cfg.model)
    msg = json.dumps([{"role": "user", "content": [{"type": "image", "image": vl["images"][0]},
                                                   {"type": "text", "text": "Put a clean mug in the coffee machine."}]}])
    assert "mm_token_type_ids" in prompt_inputs(eng.proc, msg)
    (group,) = eng.generate([PromptRequest((0, 0), "u0", msg, ["find a Mug"], 3, 7)], SamplingParams(1.0, 1.0, -1, 10), 0)
    ref = LogProbModel(vl["path"], cfg.model, temperature=1.0)
    learner = ref.logprobs(group.samples, 3)
    worst = max(abs(a - b) for s, lp in zip(group.samples, learner) for a, b in zip(s.engine_logprobs, lp))
    assert sum(len(s.response_ids) for s in group.samples) >= 6
    assert worst < 1e-4, worst
