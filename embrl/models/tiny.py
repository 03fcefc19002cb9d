"""Local models, since no hub is reachable: a byte-level BPE tokenizer trained in seconds on ALFRED text and the
action vocabularies, and random-weight Qwen2 / Qwen2.5-VL models of configurable size, saved in HF format."""

from __future__ import annotations

import json
import os
from typing import Any, Iterator, Optional

from embrl.errors import ConfigError, InputError
from embrl.safe_io import printable, staged_dir

QWEN_SPECIAL_TOKENS = [
    "<|endoftext|>", "<|im_start|>", "<|im_end|>", "<|object_ref_start|>", "<|object_ref_end|>", "<|box_start|>",
    "<|box_end|>", "<|quad_start|>", "<|quad_end|>", "<|vision_start|>", "<|vision_end|>", "<|vision_pad|>",
    "<|image_pad|>", "<|video_pad|>",
]

# Qwen2-VL's chat template in substance: string or list content, images as vision-start/pad/end.
CHAT_TEMPLATE = (
    "{% for message in messages %}"
    "{% if loop.first and message['role'] != 'system' %}<|im_start|>system\nYou are a helpful assistant.<|im_end|>\n{% endif %}"
    "<|im_start|>{{ message['role'] }}\n"
    "{% if message['content'] is string %}{{ message['content'] }}"
    "{% else %}{% for part in message['content'] %}"
    "{% if part['type'] == 'image' or 'image' in part %}<|vision_start|><|image_pad|><|vision_end|>"
    "{% elif part['type'] == 'text' %}{{ part['text'] }}{% endif %}"
    "{% endfor %}{% endif %}<|im_end|>\n"
    "{% endfor %}"
    "{% if add_generation_prompt %}<|im_start|>assistant\n{% endif %}"
)


def _corpus(src: Optional[str], limit: int) -> Iterator[str]:
    from embrl.actions import eb_alfred, eb_habitat, rft225
    from embrl.prompts import load_template

    for name in ("rft", "eb_alfred", "eb_habitat"):
        yield load_template(name)
    for space in (rft225(), eb_alfred(), eb_habitat()):
        yield space.numbered()
    # JSON plans in both vocabularies, so plan syntax tokenizes compactly
    for i, a in enumerate(rft225().actions):
        yield json.dumps({"action_id": i, "action_name": a})
    for i, a in enumerate(eb_alfred().actions):
        yield json.dumps({"action_id": i, "action_name": a})
    yield json.dumps({"reasoning_and_reflection": "", "visual_state_description": "", "language_plan": "", "executable_plan": []})
    if src and os.path.isfile(src):
        with open(src, "rb") as f:  # bytes: a text reader decodes ahead, so its error would name the wrong line
            for i in range(limit):
                line = f.readline()
                if not line:
                    break
                try:
                    r = json.loads(line.decode("utf-8")) if line.strip() else {}
                except (ValueError, RecursionError) as e:  # not UTF-8 or not JSON: a wrong --corpus, named
                    raise InputError(f"{src}:{i + 1}: not a JSON trajectory row ({type(e).__name__}); "
                                     "give ALFRED compact JSON lines as the tokenizer corpus") from None
                anns = r.get("anns") if isinstance(r, dict) else None
                for ann in anns if isinstance(anns, list) else []:
                    if isinstance(ann, dict):  # only text trains the tokenizer; other values are skipped
                        highs = ann.get("high_descs")
                        texts = [ann.get("task_desc")] + (highs if isinstance(highs, list) else [])
                        yield from (t for t in texts if isinstance(t, str))


def train_tokenizer(out_dir: str, vocab_size: int, corpus_src: Optional[str], corpus_limit: int = 2000):
    from tokenizers import Tokenizer, decoders, models, pre_tokenizers, processors, trainers
    from transformers import PreTrainedTokenizerFast

    tok = Tokenizer(models.BPE())
    tok.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False)
    tok.decoder = decoders.ByteLevel()
    tok.post_processor = processors.ByteLevel(trim_offsets=False)
    trainer = trainers.BpeTrainer(vocab_size=vocab_size, special_tokens=QWEN_SPECIAL_TOKENS, initial_alphabet=pre_tokenizers.ByteLevel.alphabet(), show_progress=False)
    tok.train_from_iterator(_corpus(corpus_src, corpus_limit), trainer=trainer)
    fast = PreTrainedTokenizerFast(
        tokenizer_object=tok, eos_token="<|im_end|>", pad_token="<|endoftext|>", bos_token=None, unk_token=None,
        additional_special_tokens=QWEN_SPECIAL_TOKENS[1:],
    )
    fast.chat_template = CHAT_TEMPLATE
    fast.padding_side = "left"
    fast.save_pretrained(out_dir)
    return fast


def check_model_out(out_dir: str, replace: bool) -> None:
    """A model is built into a new or empty directory, or, with `replace`, over a model (a directory holding
    config.json or embrl_model.json); never over other files, which the swap would delete."""
    if not out_dir:
        raise InputError("--out is empty; give the directory to write the model to")
    if os.path.exists(out_dir) and not os.path.isdir(out_dir):
        raise InputError(f"{printable(out_dir)} is a file, not a directory; give a directory to write the model to")
    if not os.path.isdir(out_dir) or not os.listdir(out_dir):
        return
    if not any(os.path.isfile(os.path.join(out_dir, n)) for n in ("config.json", "embrl_model.json")):
        raise InputError(f"{printable(out_dir)} is not empty and holds no model (no config.json); "
                         "give a new or empty directory (--replace only replaces a model)")
    if not replace:
        raise InputError(f"{printable(out_dir)} is not empty (holds a model); pass --replace to replace it")


def build_tiny_model(kind: str, out_dir: str, size: Any, corpus_src: Optional[str] = None, dtype: str = "float32",
                     replace: bool = False) -> str:
    """Tokenizer + (VL: processor config) + random-weight model in HF format, loadable from `out_dir`. Built beside
    `out_dir` and swapped in whole: no file of a replaced model survives, and an interrupted build leaves it intact."""
    if kind not in ("qwen2", "qwen2_5_vl"):
        raise ConfigError(f"unknown tiny model kind '{kind}' (qwen2 | qwen2_5_vl)")
    head_dim = size.hidden_size // size.num_attention_heads if size.num_attention_heads > 0 else 0
    if head_dim < 32 or size.hidden_size % size.num_attention_heads:
        raise ConfigError(f"model.tiny: hidden_size/num_attention_heads = {size.hidden_size}/{size.num_attention_heads}; "
                          "vLLM's CPU backend needs a whole head_dim >= 32")
    # both build without complaint and fail only at the first forward pass (or vLLM's load)
    if size.num_key_value_heads <= 0 or size.num_attention_heads % size.num_key_value_heads:
        raise ConfigError(f"model.tiny: num_attention_heads={size.num_attention_heads} must be a multiple of "
                          f"num_key_value_heads={size.num_key_value_heads}")
    # the vision rotary embedding splits each head in quarters (height, width; cos, sin)
    if kind == "qwen2_5_vl" and (size.vision_num_heads <= 0 or size.vision_hidden_size % (4 * size.vision_num_heads)):
        raise ConfigError(f"model.tiny: vision_hidden_size={size.vision_hidden_size} must be a multiple of "
                          f"4 * vision_num_heads={size.vision_num_heads} (a vision head_dim divisible by 4)")
    check_model_out(out_dir, replace)
    with staged_dir(out_dir) as tmp:
        _build(kind, tmp, size, corpus_src, dtype, head_dim)
    return out_dir


def _build(kind: str, out_dir: str, size: Any, corpus_src: Optional[str], dtype: str, head_dim: int) -> None:
    import torch
    from transformers import Qwen2_5_VLConfig, Qwen2_5_VLForConditionalGeneration, Qwen2Config, Qwen2ForCausalLM

    torch.manual_seed(size.seed)
    tok = train_tokenizer(out_dir, size.vocab_size, corpus_src, size.tokenizer_corpus_trajectories)
    vocab = max(size.vocab_size, len(tok))
    ids = {t: tok.convert_tokens_to_ids(t) for t in QWEN_SPECIAL_TOKENS}
    text = dict(
        vocab_size=vocab, hidden_size=size.hidden_size, intermediate_size=size.intermediate_size,
        num_hidden_layers=size.num_hidden_layers, num_attention_heads=size.num_attention_heads,
        num_key_value_heads=size.num_key_value_heads, max_position_embeddings=size.max_position_embeddings,
        tie_word_embeddings=True, bos_token_id=ids["<|endoftext|>"], eos_token_id=ids["<|im_end|>"], pad_token_id=ids["<|endoftext|>"],
    )
    if kind == "qwen2":
        model = Qwen2ForCausalLM(Qwen2Config(**text))
    else:
        half = head_dim // 2
        section = [half - 2 * (half // 3), half // 3, half // 3]  # temporal, height, width; sums to head_dim/2
        text["rope_parameters"] = {"rope_type": "default", "rope_theta": 1000000.0, "mrope_section": section}
        vision = dict(
            depth=size.vision_depth, hidden_size=size.vision_hidden_size, num_heads=size.vision_num_heads,
            intermediate_size=size.vision_intermediate_size, out_hidden_size=size.hidden_size, patch_size=14,
            spatial_merge_size=2, temporal_patch_size=2, window_size=56, fullatt_block_indexes=[size.vision_depth - 1],
        )
        cfg = Qwen2_5_VLConfig(
            text_config=text, vision_config=vision, image_token_id=ids["<|image_pad|>"], video_token_id=ids["<|video_pad|>"],
            vision_start_token_id=ids["<|vision_start|>"], vision_end_token_id=ids["<|vision_end|>"], tie_word_embeddings=True,
        )
        model = Qwen2_5_VLForConditionalGeneration(cfg)
        from embrl.models.processor import save_image_processor

        save_image_processor(out_dir)
    model.generation_config.eos_token_id = ids["<|im_end|>"]
    model.generation_config.pad_token_id = ids["<|endoftext|>"]
    model.to(getattr(torch, dtype)).save_pretrained(out_dir)
    with open(os.path.join(out_dir, "embrl_model.json"), "w") as f:
        json.dump({"kind": kind, "built_by": "embrl model tiny", "size": {k: getattr(size, k) for k in vars(size)}}, f, indent=2,
                  allow_nan=False)


def model_kind(path: str) -> str:
    with open(os.path.join(path, "config.json")) as f:
        mt = json.load(f).get("model_type", "")
    return "qwen2_5_vl" if mt.startswith("qwen2_5_vl") else ("qwen2_vl" if mt.startswith("qwen2_vl") else "qwen2")


def ensure_model(cfg: Any) -> str:
    """The policy directory; builds the tiny model there when allowed and absent."""
    path = cfg.model.path
    if os.path.isfile(os.path.join(path, "config.json")):
        return path
    if not cfg.model.build_tiny_if_missing:
        raise FileNotFoundError(f"'model.path' {path} holds no HF model (config.json); build one with `embrl model tiny` "
                                "or set model.build_tiny_if_missing=true to build a random-weight tiny one there")
    if os.path.isdir(path) and os.listdir(path):
        raise FileNotFoundError(f"'model.path' {path} holds files but no HF model (config.json); "
                                "model.build_tiny_if_missing only builds into a missing or empty directory")
    return build_tiny_model(cfg.model.kind, path, cfg.model.tiny, corpus_src=cfg.data.src)


def load_model(path: str, dtype: str = "float32", attn_implementation: str = "eager"):
    import torch
    from transformers import AutoModelForCausalLM, Qwen2_5_VLForConditionalGeneration

    kw = dict(dtype=getattr(torch, dtype), attn_implementation=attn_implementation)
    if model_kind(path) == "qwen2_5_vl":
        return Qwen2_5_VLForConditionalGeneration.from_pretrained(path, **kw)
    return AutoModelForCausalLM.from_pretrained(path, **kw)
