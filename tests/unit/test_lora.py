"""LoRA as a learner option (embrl/learner/lora.py): only the adapters train, the engines and checkpoints get the
merged weights under the plain model's names (numbers equal to the learner's), resume continues exactly."""

import pytest
import torch

pytest.importorskip("peft")

from embrl.config import ConfigError, load_config  # noqa: E402
from embrl.learner.policy import PolicyLearner  # noqa: E402
from embrl.learner.weight_sync import fingerprint  # noqa: E402
from embrl.models.tiny import build_tiny_model, load_model  # noqa: E402
from tests.conftest import SUBSET_TRAIN  # noqa: E402

LORA = {"learner.lora_rank": 4, "learner.lora_alpha": 8, "learner.lora_target_modules": "[q_proj,v_proj,down_proj]"}


@pytest.fixture(scope="module")
def text_model(tmp_path_factory):
    d = str(tmp_path_factory.mktemp("m"))
    build_tiny_model("qwen2", d, load_config(None).model.tiny, SUBSET_TRAIN)
    return d


def _cfg(**kw):
    over = ["learner.backend=torch", "learner.num_gpus_per_node=1", "rft.train_batch_size=8", "rft.micro_train_batch_size=4",
            "rollout.n_samples_per_prompt=4", "learner.learning_rate=1e-2", "learner.lr_scheduler=constant", "model.kind=qwen2", "resources.use_gpu=false"]
    return load_config(None, over + [f"{k}={v}" for k, v in {**LORA, **kw}.items()])


def _samples(n=8, seed=0):
    from tests.unit.test_learner import _samples as learner_samples

    return learner_samples(n, seed, prompt_max=40, response_max=20)


def _step(lr, seed=0):
    samples = _samples(seed=seed)
    old = lr.logprobs(samples, 4)
    return lr.train_round(samples, old, None, len(samples), sum(len(s.response_ids) for s in samples))


def _logits(model, ids):
    with torch.no_grad():
        return model(input_ids=ids).logits


def test_lora_trains_the_adapters_only_and_syncs_merged_weights_that_an_engine_reproduces(text_model):
    from embrl.rollout.hf import HFBackend

    torch.manual_seed(0)
    lr = PolicyLearner(text_model, _cfg())
    plain = load_model(text_model, "float32")
    names = dict(plain.named_parameters())
    trainable = [n for n, p in lr.model.named_parameters() if p.requires_grad]
    assert trainable and all(".lora_" in n for n in trainable)
    assert len(lr.lora_modules) == 3 * plain.config.num_hidden_layers
    base_before, frozen_before = lr.frozen_checksum(), {n: p.detach().clone() for n, p in lr.model.named_parameters() if not p.requires_grad}
    for s in range(3):
        stats = _step(lr, s)
        assert stats["grad_norm"] > 0
    assert lr.frozen_checksum() == base_before
    assert all(torch.equal(p, frozen_before[n]) for n, p in lr.model.named_parameters() if not p.requires_grad)

    # what the engines get: the adapted weights merged, under the plain names, with the rest of their layers (vLLM
    # loads whole modules: q and v without k and the biases would leave its fused qkv half uninitialized)
    state = lr.trainable_state()
    assert set(state) == {n for n in names if n.startswith("model.layers.")}
    moved = max(float((state[n] - names[n].detach()).abs().max()) for n in state)
    assert moved > 1e-4  # training changed them (B starts at 0, so the merge is the base until a step)
    eng = HFBackend(text_model, load_config(None, ["model.kind=qwen2"]).model)
    assert eng.load_weights(state, 1) == fingerprint(lr.sync_params())
    assert eng.weights_checksum() == lr.checksum(False) != tensor_checksum_of(plain)
    ids = torch.tensor([[5, 17, 99, 300, 41, 7, 1200, 64]])
    lr.model.eval()
    assert torch.allclose(_logits(eng.model, ids), _logits(lr.model, ids), atol=1e-5)
    assert not torch.allclose(_logits(plain, ids), _logits(lr.model, ids), atol=1e-3)


def tensor_checksum_of(model):
    from embrl.samples import tensor_checksum

    return tensor_checksum(dict(model.named_parameters()))


def test_lora_checkpoint_is_the_merged_model_and_resume_continues_exactly(text_model, tmp_path):
    torch.manual_seed(0)
    a = PolicyLearner(text_model, _cfg())
    _step(a, 0)
    a.save_model(str(tmp_path / "model"), text_model)
    a.save_state(str(tmp_path))
    saved = load_model(str(tmp_path / "model"), "float32")  # a plain HF directory: no adapter files, plain names
    ids = torch.tensor([[9, 18, 270, 33, 1500, 2, 44]])
    a.model.eval()
    assert torch.allclose(_logits(saved, ids), _logits(a.model, ids), atol=1e-5)
    a.model.train()
    st = torch.load(tmp_path / "learner_rank0.pt", weights_only=True)
    assert st["model"] and all(".lora_" in n for n in st["model"])  # the frozen base is not copied into every checkpoint
    _step(a, 1)

    torch.manual_seed(123)  # other fresh adapter weights: the resume must overwrite them
    b = PolicyLearner(text_model, _cfg())
    b.load_state(str(tmp_path))
    _step(b, 1)
    assert b.step == a.step == 2
    wa, wb = a.trainable_state(), b.trainable_state()
    assert all(torch.allclose(wa[n], wb[n], atol=1e-6) for n in wa)

    full = PolicyLearner(text_model, _cfg(**{"learner.lora_rank": 0}))
    with pytest.raises(ValueError, match="with LoRA but 'learner.lora_rank' is 0"):
        full.load_state(str(tmp_path))


def test_lora_sft_trains_adapters_and_writes_a_merged_model(text_model, tmp_path):
    from embrl.data.sft_expert import build_sft_expert
    from embrl.sft import run_sft

    rows = str(tmp_path / "rows")
    cfg = _cfg(**{"data.sft_target": "compact", "data.render_observations": "false"})
    build_sft_expert(SUBSET_TRAIN, rows, cfg, progress=False)
    cfg = _cfg(**{"model.path": text_model, "model.build_tiny_if_missing": "false", "sft.dataset": rows, "sft.output_dir": str(tmp_path / "out"),
                  "sft.max_samples": 8, "sft.per_device_batch_size": 4, "sft.num_train_epochs": 3, "sft.learning_rate": 5e-3,
                  "sft.zero_stage": 0, "sft.bf16": "false", "sft.user_from": "'## Now the human instruction is:'",
                  "sft.eval_fraction": 0.0})
    out = run_sft(cfg, progress=False)
    assert out["last_loss"] < out["first_loss"]
    plain = dict(load_model(text_model, "float32").named_parameters())
    trained = dict(load_model(out["model"], "float32").named_parameters())
    changed = {n for n in plain if not torch.equal(plain[n], trained[n])}
    assert changed == {n for n in plain if n.endswith(("q_proj.weight", "v_proj.weight", "down_proj.weight"))}
    assert out["trainable_parameters"] < sum(p.numel() for p in plain.values()) / 10


@pytest.mark.parametrize("over, match", [
    ({"learner.lora_target_modules": "[]"}, "lora_target_modules' must be a non-empty list"),
    ({"learner.backend": "deepspeed", "learner.zero_stage": 3}, "ZeRO-3"),
    ({"learner.lora_rank": -1}, "learner.lora_rank"),
    ({"learner.lora_dropout": 1.0}, "learner.lora_dropout"),
])
def test_bad_lora_settings_name_the_key(over, match):
    with pytest.raises(ConfigError, match=match):
        _cfg(**over)


def test_unknown_target_modules_name_the_key_and_the_models_layers(text_model):
    with pytest.raises(ValueError, match=r"lora_target_modules' \['qkv'\] matches no module.*q_proj"):
        PolicyLearner(text_model, _cfg(**{"learner.lora_target_modules": "[qkv]"}))


def test_lora_layers_adapts_only_the_top_layers_and_the_rest_stays_the_base(text_model):
    torch.manual_seed(0)
    lr = PolicyLearner(text_model, _cfg(**{"learner.lora_layers": 1}))
    plain = load_model(text_model, "float32")
    top = plain.config.num_hidden_layers - 1
    assert top >= 1 and len(lr.lora_modules) == 3 and all(f".layers.{top}." in n for n in lr.lora_modules)
    assert _step(lr)["grad_norm"] > 0 and _step(lr, 1)["grad_norm"] > 0
    state = lr.trainable_state()
    assert set(state) == {n for n, _ in plain.named_parameters() if f".layers.{top}." in n}  # the adapted layer, whole
    names = dict(plain.named_parameters())
    assert max(float((state[n] - names[n].detach()).abs().max()) for n in state) > 1e-4
    adapted = ("q_proj.weight", "v_proj.weight", "down_proj.weight")
    assert all(torch.equal(state[n], names[n].detach()) for n in state if not n.endswith(adapted))  # the rest as it was
    with pytest.raises(ValueError, match=rf"'learner.lora_layers'={top + 2}: this model has {top + 1} decoder layers"):
        PolicyLearner(text_model, _cfg(**{"learner.lora_layers": top + 2}))
    with pytest.raises(ConfigError, match="learner.lora_layers"):
        _cfg(**{"learner.lora_layers": 0})
