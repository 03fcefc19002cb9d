"""A small Qwen2.5-VL processor: `Qwen2_5_VLProcessor` imports torchvision, which must not be installed on CPU
machines; this one uses the PIL image processor and expands each <|image_pad|> to grid_thw.prod() // merge^2
tokens, which is what the model's vision tower produces."""

from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Any, List, Optional, Sequence

IMAGE_PAD = "<|image_pad|>"
VIDEO_PAD = "<|video_pad|>"
PROCESSOR_DIR = "image_processor"
# the tokens that mark where image features go: a sampled one would make the learner's processor count an image
# that has no features ("Image features and image tokens do not match"), so engines never emit them
VISION_TOKENS = ("<|vision_start|>", "<|vision_end|>", "<|vision_pad|>", "<|image_pad|>", "<|video_pad|>")


def vision_token_ids(tok: Any) -> List[int]:
    """The ids of VISION_TOKENS that `tok` (a transformers tokenizer, or a processor holding one) knows."""
    tok = tokenizer_of(tok)
    vocab = tok.get_vocab()
    return sorted(vocab[t] for t in VISION_TOKENS if t in vocab)


def mm_token_type_ids(input_ids, tok: Any):
    """0 for text, 1 for an image placeholder, 2 for a video one, like HF's own Qwen2.5-VL processor: transformers
    5.x computes Qwen2.5-VL's 3-D (M-RoPE) positions only when this is passed, and falls back to 1-D positions
    without a word otherwise, while vLLM always samples with M-RoPE."""
    import torch

    tok = tokenizer_of(tok)
    out = torch.zeros_like(input_ids, dtype=torch.int32)
    for token, kind in ((IMAGE_PAD, 1), (VIDEO_PAD, 2)):
        i = _token_id(tok, token)
        if i is not None:
            out[input_ids == i] = kind
    return out


def _token_id(tok: Any, token: str) -> Optional[int]:
    """`token`'s id, None when the vocabulary lacks it. Not through get_vocab(), which builds a dict of the whole
    vocabulary (151k entries for Qwen2.5-VL) and is called for every prompt and micro-batch."""
    i = tok.convert_tokens_to_ids(token)
    return i if isinstance(i, int) and tok.convert_ids_to_tokens(i) == token else None


def save_image_processor(out_dir: str, min_pixels: int = 56 * 56, max_pixels: int = 112 * 112) -> None:
    from transformers import Qwen2VLImageProcessorPil

    ip = Qwen2VLImageProcessorPil(min_pixels=min_pixels, max_pixels=max_pixels, patch_size=14, merge_size=2, temporal_patch_size=2)
    ip.save_pretrained(out_dir)


def _load_image_processor(path: str, **kwargs: Any) -> Any:
    """The class vLLM's HF processor resolves for this checkpoint on this machine (transformers' auto class): the
    torchvision backend where torchvision is installed, as on GPU machines, else the PIL one. Forcing the PIL class
    would have the learner and the engines resize the same frame with different code on GPUs."""
    from transformers import AutoImageProcessor

    return AutoImageProcessor.from_pretrained(path, **kwargs)


@dataclass
class VLProcessor:
    tokenizer: Any
    image_processor: Any
    merge_size: int = 2

    @classmethod
    def from_pretrained(cls, path: str, min_pixels: Optional[int] = None, max_pixels: Optional[int] = None) -> "VLProcessor":
        from transformers import AutoTokenizer

        tok = AutoTokenizer.from_pretrained(path)
        kwargs = {}
        if min_pixels:
            kwargs["min_pixels"] = min_pixels
        if max_pixels:
            kwargs["max_pixels"] = max_pixels
        ip = _load_image_processor(path, **kwargs)
        if min_pixels or max_pixels:  # older/newer versions read size or min/max_pixels
            if hasattr(ip, "size") and isinstance(ip.size, dict):
                ip.size = {"shortest_edge": min_pixels or ip.size.get("shortest_edge"), "longest_edge": max_pixels or ip.size.get("longest_edge")}
        return cls(tok, ip, getattr(ip, "merge_size", 2))

    def images(self, images: Sequence[Any]):
        from PIL import Image

        pil = [im if isinstance(im, Image.Image) else Image.open(im).convert("RGB") for im in images]
        out = self.image_processor(images=pil, return_tensors="pt")
        return out["pixel_values"], out["image_grid_thw"]

    def expand(self, text: str, grid_thw) -> str:
        """Replaces the i-th <|image_pad|> by as many pads as image i yields tokens."""
        parts = text.split(IMAGE_PAD)
        if len(parts) - 1 != (0 if grid_thw is None else len(grid_thw)):
            raise ValueError(f"text has {len(parts) - 1} image placeholders but {0 if grid_thw is None else len(grid_thw)} images")
        out = [parts[0]]
        for i, rest in enumerate(parts[1:]):
            n = int(grid_thw[i].prod()) // (self.merge_size ** 2)
            out.append(IMAGE_PAD * n + rest)
        return "".join(out)

    def __call__(self, text: str, images: Optional[Sequence[Any]] = None) -> dict:
        pixel_values = grid = None
        if images:
            pixel_values, grid = self.images(images)
        ids = self.tokenizer(self.expand(text, grid), add_special_tokens=False, return_tensors="pt")
        out = {"input_ids": ids["input_ids"], "attention_mask": ids["attention_mask"]}
        if images:
            out.update(pixel_values=pixel_values, image_grid_thw=grid, mm_token_type_ids=mm_token_type_ids(out["input_ids"], self.tokenizer))
        return out

    def batch_images(self, input_ids, images: Sequence[Any]) -> dict:
        """The vision inputs of a padded batch whose rows already hold their expanded placeholders (learner, SFT)."""
        pixel_values, grid = self.images(images)
        return {"pixel_values": pixel_values, "image_grid_thw": grid, "mm_token_type_ids": mm_token_type_ids(input_ids, self.tokenizer)}


def load_processor(path: str, cfg_model: Any = None):
    """VL dirs get the VLProcessor; text dirs the tokenizer alone."""
    from transformers import AutoTokenizer

    if os.path.isfile(os.path.join(path, "preprocessor_config.json")):
        mn = getattr(cfg_model, "image_min_pixels", None)
        mx = getattr(cfg_model, "image_max_pixels", None)
        return VLProcessor.from_pretrained(path, mn, mx)
    return AutoTokenizer.from_pretrained(path)


def tokenizer_of(proc) -> Any:
    return proc.tokenizer if isinstance(proc, VLProcessor) else proc


def text_only_messages(messages: List[dict]) -> List[dict]:
    """Each turn's list of content parts joined into one string: most text models' chat templates (ChatML in
    SmolLM2, Llama's) concatenate `content` as a string and fail on the MM-Eureka list layout."""
    out = []
    for i, m in enumerate(messages):
        content = m.get("content")
        if isinstance(content, list):
            parts = []
            for part in content:
                kind = part.get("type") if isinstance(part, dict) else None
                if kind == "image" or (isinstance(part, dict) and "image" in part):
                    raise ValueError(f"message {i} ({m.get('role')}) holds an image but the model is text-only; use a VL model or drop the images")
                if kind != "text":
                    raise ValueError(f"message {i} ({m.get('role')}): content part of type {kind!r}; a text-only model takes 'text' parts")
                parts.append(part.get("text", ""))
            m = {**m, "content": "".join(parts)}
        out.append(m)
    return out


def chat_text(proc, messages: List[dict], add_generation_prompt: bool = True, vl: Optional[bool] = None) -> str:
    """The one place a chat template is applied: VL models (Qwen-VL) keep the list of content parts their template
    renders images from; text models get plain-string content. `vl` defaults to the processor's kind."""
    if vl is None:
        vl = isinstance(proc, VLProcessor)
    msgs = messages if vl else text_only_messages(messages)
    return tokenizer_of(proc).apply_chat_template(msgs, tokenize=False, add_generation_prompt=add_generation_prompt)
