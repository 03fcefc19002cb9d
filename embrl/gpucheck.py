"""`make gpu-check` / `python -m embrl.gpucheck`: what CPU tests cannot exercise, run below Ray on one device.

The GPU machine this is meant for has torch, transformers and pytest only (no Ray, vLLM, DeepSpeed unless its wheel
is carried, no omegaconf, no network), so nothing here imports `embrl.config`: the few config fields the learner and
the hf engine read are built as plain namespaces. `--device cpu` runs the same checks with their CPU stand-ins
(gloo for NCCL, shared memory for CUDA IPC), which is how CI tests this script. Prints one table: check, result,
figure, seconds; a check whose package is missing is a SKIP with the reason. Exit 1 when a check fails.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import math
import os
import sys
import tempfile
import time
import traceback
from types import SimpleNamespace
from typing import Any, Callable, Dict, List, Optional, Tuple

import torch

ROWS_HEADER = ("check", "result", "figure", "seconds")


class Skip(Exception):
    """A check that cannot run here (a missing package or device); the message says why."""


# ---------------------------------------------------------------------------------------------- config stand-ins
def tiny_size(**over: Any) -> SimpleNamespace:
    """embrl.config.TinyModelConfig's fields (its defaults), without importing omegaconf."""
    size = dict(vocab_size=2048, hidden_size=128, num_hidden_layers=2, num_attention_heads=4, num_key_value_heads=2,
                intermediate_size=256, max_position_embeddings=8192, vision_depth=2, vision_hidden_size=64,
                vision_num_heads=2, vision_intermediate_size=128, tokenizer_corpus_trajectories=0, seed=0)
    size.update(over)
    return SimpleNamespace(**size)


def learner_cfg(dtype: str, backend: str = "torch", zero_stage: int = 0, bf16: bool = False, lr: float = 1e-3,
                attn: str = "sdpa", micro: int = 2, train_batch: int = 4) -> SimpleNamespace:
    """The fields PolicyLearner, LogProbModel and HFBackend read (the names of embrl.config's schema). lr is large
    so that one Adam step moves bf16 weights by more than their spacing."""
    model = SimpleNamespace(dtype=dtype, attn_implementation=attn, gradient_checkpointing=False, freeze_visual_encoder=True,
                            freeze_projector=True, image_min_pixels=56 * 56, image_max_pixels=112 * 112)
    rollout = SimpleNamespace(temperature=0.7, top_p=0.9, top_k=-1, sync_backend="nccl")
    learner = SimpleNamespace(backend=backend, zero_stage=zero_stage, adam_offload=False, bf16=bf16, learning_rate=lr,
                              lr_scheduler="constant", lr_warmup_ratio=0.0, adam_betas=[0.9, 0.95], weight_decay=0.0,
                              max_norm=1.0, share_prefix=True, lora_rank=0)
    rft = SimpleNamespace(micro_train_batch_size=micro, train_batch_size=train_batch, max_epochs=1, loss_agg="seq-mean-token-mean",
                          length_grouping=True, eps_clip_low=0.2, eps_clip_high=0.2, init_kl_coef=0.0, kl_estimator="k3",
                          importance_correction="none", tis_cap=2.0)
    return SimpleNamespace(model=model, rollout=rollout, learner=learner, rft=rft)


# ---------------------------------------------------------------------------------------------- fixtures
def build_vl_model(root: str) -> str:
    from embrl.models.tiny import build_tiny_model

    return build_tiny_model("qwen2_5_vl", os.path.join(root, "tiny-vl"), tiny_size(), replace=True)


def observation(root: str) -> str:
    """A 112x112 image with structure (a gradient), as a file: samples carry image paths."""
    from PIL import Image

    path = os.path.join(root, "obs.png")
    if not os.path.exists(path):
        img = Image.new("RGB", (112, 112))
        img.putdata([(x * 2, y * 2, (x + y) % 256) for y in range(112) for x in range(112)])
        img.save(path)
    return path


def vl_message(image: str, text: str = "Put a clean mug in the coffee machine.") -> str:
    return json.dumps([{"role": "user", "content": [{"type": "image", "image": image}, {"type": "text", "text": text}]}])


def vl_samples(model_dir: str, image: str, n: int = 4, response_len: int = 12, seed: int = 0) -> List[Any]:
    """A group of n samples of one image prompt with random responses and fixed advantages."""
    from embrl.models.processor import load_processor, tokenizer_of
    from embrl.rollout.hf import prompt_inputs
    from embrl.samples import Sample

    proc = load_processor(model_dir, learner_cfg("float32").model)
    prompt = prompt_inputs(proc, vl_message(image))["input_ids"][0].tolist()
    g = torch.Generator().manual_seed(seed)
    vocab = len(tokenizer_of(proc))
    out = []
    for i in range(n):
        resp = torch.randint(20, vocab, (response_len - i,), generator=g).tolist()
        s = Sample((0, i), "u0", i, prompt, resp, "", [], 0, 0, [], [image])
        s.advantage = (1.0, -1.0, 0.5, -0.25)[i % 4]  # not zero-sum, so the first round's loss is not 0 by symmetry
        out.append(s)
    return out


def _sync(device: str) -> None:
    if device == "cuda":
        torch.cuda.synchronize()


def train_once(learner: Any, samples: List[Any], device: str) -> Tuple[Dict[str, float], float]:
    """(the round's stats, the largest absolute change of a trainable parameter)."""
    before = learner.trainable_state()
    old = learner.logprobs(samples, learner.cfg.rft.micro_train_batch_size)
    n_tokens = sum(len(s.response_ids) for s in samples)
    stats = learner.train_round(samples, old, None, len(samples), n_tokens)
    _sync(device)
    after = learner.trainable_state()
    change = max(float((after[k].float() - before[k].float()).abs().max()) for k in before)
    return stats, change


def _finite(*xs: float) -> bool:
    return all(math.isfinite(float(x)) for x in xs)


# ---------------------------------------------------------------------------------------------- checks
def check_learner_bf16(ctx: Dict[str, Any]) -> str:
    from embrl.learner.policy import PolicyLearner

    device = ctx["device"]
    dtype = "bfloat16" if device == "cuda" or _cpu_bf16() else "float32"
    cfg = learner_cfg(dtype)
    if device == "cuda":
        torch.cuda.empty_cache()
        torch.cuda.reset_peak_memory_stats()
    learner = PolicyLearner(ctx["model"], cfg, device=device)
    stats, change = train_once(learner, ctx["samples"], device)
    ctx["peak"] = torch.cuda.max_memory_allocated() / 2**20 if device == "cuda" else None
    ctx["peak_params"] = sum(p.numel() for p in learner.model.parameters())
    ctx["estimate"] = estimated_round_mib(cfg, ctx["model"], ctx["samples"], dtype)
    assert next(learner.model.parameters()).dtype == getattr(torch, dtype), "the learner's weights are not in the configured dtype"
    assert _finite(stats["policy_loss"], stats["grad_norm"]), f"loss {stats['policy_loss']}, grad norm {stats['grad_norm']}"
    assert stats["grad_norm"] > 0 and change > 0, f"one round changed no trainable weight (grad norm {stats['grad_norm']})"
    del learner
    return f"{dtype}: loss {stats['policy_loss']:.4g}, grad norm {stats['grad_norm']:.4g}, max |dw| {change:.3g}"


def _cpu_bf16() -> bool:
    """bf16 matmuls on this CPU (any recent x86/ARM torch build emulates them; a failure means no)."""
    try:
        a = torch.ones(4, 4, dtype=torch.bfloat16)
        return bool(torch.isfinite(a @ a).all())
    except RuntimeError:
        return False


def check_deepspeed_zero3(ctx: Dict[str, Any]) -> str:
    if importlib.util.find_spec("deepspeed") is None:
        raise Skip("deepspeed is not installed (carry its wheel to run this)")
    try:
        import deepspeed  # noqa: F401
    except Exception as e:  # a carried wheel that cannot load here (ops, CUDA version) is a reason, not a crash
        raise Skip(f"deepspeed does not import: {type(e).__name__}: {str(e)[:120]}") from e
    import torch.distributed as dist

    from embrl.learner.policy import PolicyLearner

    device = ctx["device"]
    cfg = learner_cfg("float32", backend="deepspeed", zero_stage=3, bf16=True, lr=1e-3)
    learner = PolicyLearner(ctx["model"], cfg, device=device)
    try:
        backend = dist.get_backend() if dist.is_initialized() else "none"
        stats, change = train_once(learner, ctx["samples"], device)
        partitioned = sum(1 for p in learner.model.parameters() if hasattr(p, "ds_shape"))
        assert partitioned > 0, "no parameter is ZeRO-3 partitioned"
        assert _finite(stats["policy_loss"], stats["grad_norm"]), f"loss {stats['policy_loss']}, grad norm {stats['grad_norm']}"
        assert change > 0, "one round changed no trainable weight"
        want = "nccl" if device == "cuda" else "gloo"
        assert backend == want, f"the process group is {backend}, not {want}"
    finally:
        del learner
        if dist.is_initialized():
            dist.destroy_process_group()
    return f"{backend}, {partitioned} partitioned params: grad norm {stats['grad_norm']:.4g}, max |dw| {change:.3g}"


def check_hf_engine_logprobs(ctx: Dict[str, Any]) -> str:
    from embrl.loss import token_logprobs
    from embrl.models.processor import mm_token_type_ids
    from embrl.rollout.hf import HFBackend, prompt_inputs
    from embrl.rollout.processed import processed_logprobs
    from embrl.samples import PromptRequest, SamplingParams

    device = ctx["device"]
    # float32: the check is of the convention (which distribution), not of bf16 rounding between cached and full passes
    eng = HFBackend(ctx["model"], learner_cfg("float32").model, device=device)
    T, P = 0.7, 0.9
    req = PromptRequest((0, 0), "u0", vl_message(ctx["image"]), ["find a Mug"], 4, 3)
    (group,) = eng.generate([req], SamplingParams(T, P, -1, 24), 0)
    worst, tokens = 0.0, 0
    inputs = {k: v.to(device) for k, v in prompt_inputs(eng.proc, req.message).items()}
    for s in group.samples:
        ids = torch.tensor([s.prompt_ids + s.response_ids], device=device)
        with torch.no_grad():
            logits = eng.model(input_ids=ids, attention_mask=torch.ones_like(ids), pixel_values=inputs["pixel_values"],
                               image_grid_thw=inputs["image_grid_thw"], mm_token_type_ids=mm_token_type_ids(ids, eng.proc)).logits[0]
        logits = logits[len(s.prompt_ids) - 1: ids.shape[1] - 1].cpu()
        logits[:, eng.banned] = float("-inf")  # the engine never samples the vision placeholders
        want = processed_logprobs(logits, torch.tensor(s.response_ids), T, P, -1)
        got = torch.tensor(s.engine_logprobs, dtype=torch.float64)
        assert torch.isfinite(want).all(), "a sampled token lies outside the nucleus the reference computes"
        # the learner's policy log-probs are temperature-scaled only; renormalising over the nucleus can only raise them
        policy = token_logprobs(logits.unsqueeze(0), torch.tensor([s.response_ids]), T)[0].double()
        assert bool((got >= policy - 1e-4).all()), "an engine log-prob lies below the learner's untruncated one"
        worst = max(worst, float((got - want).abs().max()))
        tokens += len(s.response_ids)
    ctx["logprob_diff"] = worst
    assert worst < 2e-3, f"engine vs processed reference log-probs differ by {worst:.3g}"
    del eng
    return f"T={T} top-p={P}, {tokens} tokens: max |dlogp| {worst:.2e}"


def check_mrope(ctx: Dict[str, Any]) -> str:
    """Issue 44 item 2 on the device in bf16: the learner scores an image sample with Qwen2.5-VL's 3-D rope positions
    (mm_token_type_ids), equal to the model called on the processor's inputs, and leaves the offset the tiny model's
    16 image tokens (an 8x8 patch grid merged 2x2, 4 rows of positions) imply: 4 - 16 = -12."""
    from embrl.learner.batching import collate, response_start
    from embrl.learner.policy import LogProbModel
    from embrl.learner.prefix import forward_logits
    from embrl.loss import token_logprobs
    from embrl.models.processor import mm_token_type_ids
    from embrl.rollout.hf import prompt_inputs

    device = ctx["device"]
    dtype = "bfloat16" if device == "cuda" or _cpu_bf16() else "float32"
    ref = LogProbModel(ctx["model"], learner_cfg(dtype).model, temperature=1.0, device=device)
    s = ctx["samples"][0]
    got = torch.tensor(ref.logprobs([s], 1)[0], dtype=torch.float64)
    grid = prompt_inputs(ref.proc, vl_message(ctx["image"]))["image_grid_thw"][0].tolist()
    image_tokens, rows = grid[0] * grid[1] * grid[2] // 4, max(grid[1], grid[2]) // 2
    delta = int(ref.model.model.rope_deltas.reshape(-1)[0])
    assert delta == rows - image_tokens, f"rope offset {delta}, M-RoPE gives {rows - image_tokens} for grid {grid}"
    inputs = {k: v.to(device) for k, v in prompt_inputs(ref.proc, vl_message(ctx["image"])).items()}
    ids = torch.tensor([s.prompt_ids + s.response_ids], device=device)
    assert inputs["input_ids"][0].tolist() == s.prompt_ids, "the sample's prompt is not the processor's"
    with torch.no_grad():
        logits = ref.model(input_ids=ids, attention_mask=torch.ones_like(ids), pixel_values=inputs["pixel_values"],
                           image_grid_thw=inputs["image_grid_thw"], mm_token_type_ids=mm_token_type_ids(ids, ref.proc)).logits
    want = token_logprobs(logits[:, len(s.prompt_ids) - 1:-1], ids[:, len(s.prompt_ids):], 1.0, ref._banned_t())[0].double().cpu()
    diff = float((got - want).abs().max())
    tol = 2e-2 if dtype == "bfloat16" else 1e-4
    assert diff < tol, f"learner vs model log-probs on an image sample differ by {diff:.3g} ({dtype})"
    batch = collate([s], ref.proc, ref.pad_id, banned=ref.banned)
    batch.pop("mm_token_type_ids")  # the 1-D positions the learner ran before: a figure, not asserted in bf16
    start = response_start([s])
    with torch.no_grad():
        one_d = token_logprobs(forward_logits(ref.model, batch, device, start), batch["input_ids"][:, start + 1:].to(device), 1.0,
                               ref._banned_t())[0, -len(s.response_ids):].double().cpu()
    del ref
    return f"{dtype}: rope offset {delta}, max |dlogp| vs model {diff:.2e} (1-D positions: {float((one_d - got).abs().max()):.2e})"


def check_image_processors(ctx: Dict[str, Any]) -> str:
    """Where torchvision is installed (GPU machines) transformers resolves Qwen2.5-VL's image processor to its
    torchvision backend, as vLLM does and embrl now does too; the PIL backend is what the CPU tests run. How far the
    two are apart on the same frames: patch grids must be equal (else the image token counts differ), pixel values and
    the model's log-probs of an image sample are figures."""
    if importlib.util.find_spec("torchvision") is None:
        raise Skip("torchvision is not installed: only the PIL backend exists here (the one the CPU tests run)")
    from PIL import Image

    try:
        from transformers import Qwen2VLImageProcessor, Qwen2VLImageProcessorPil
    except ImportError as e:  # transformers < 5 has one backend per class name
        raise Skip(f"this transformers has no PIL/torchvision backend pair: {e}") from e

    from embrl.models.processor import load_processor, mm_token_type_ids
    from embrl.models.tiny import load_model

    device = ctx["device"]
    text_proc = load_processor(ctx["model"], learner_cfg("float32").model)
    frames = [Image.open(ctx["image"]).convert("RGB"), Image.open(ctx["image"]).convert("RGB").resize((300, 200))]
    tv, pil = Qwen2VLImageProcessor.from_pretrained(ctx["model"]), Qwen2VLImageProcessorPil.from_pretrained(ctx["model"])
    worst_px = 0.0
    for f in frames:
        a, b = tv(images=[f], return_tensors="pt"), pil(images=[f], return_tensors="pt")
        assert torch.equal(a["image_grid_thw"], b["image_grid_thw"]), f"patch grids differ: {a['image_grid_thw']} vs {b['image_grid_thw']}"
        worst_px = max(worst_px, float((a["pixel_values"].float() - b["pixel_values"].float()).abs().max()))
    s = ctx["samples"][0]
    model = load_model(ctx["model"], "float32", "sdpa").to(device).eval()
    ids = torch.tensor([s.prompt_ids + s.response_ids], device=device)
    lps = []
    for proc in (tv, pil):
        px = proc(images=[frames[0]], return_tensors="pt")
        with torch.no_grad():
            logits = model(input_ids=ids, pixel_values=px["pixel_values"].to(device), image_grid_thw=px["image_grid_thw"].to(device),
                           mm_token_type_ids=mm_token_type_ids(ids, text_proc)).logits[0].float()
        lps.append(torch.log_softmax(logits[len(s.prompt_ids) - 1:-1], -1).gather(1, ids[0, len(s.prompt_ids):, None]).cpu())
    del model
    return f"grids equal; max |dpixel| {worst_px:.2e}, max |dlogp| (float32) {float((lps[0] - lps[1]).abs().max()):.2e}"


def ipc_child(requests: Any, device: str, queue: Any) -> None:
    """The engine's side, in a process of its own: each bucket's handle as it comes (None ends), opened, copies
    loaded, both fingerprinted, answered before the parent frees the bucket and exports the next."""
    try:
        from embrl.learner import weight_sync
        from embrl.learner.weight_sync import fingerprint, open_ipc

        if device == "cuda":
            torch.cuda.set_device(0)
        while True:
            handles = requests.get(timeout=120)
            if handles is None:
                return
            if device != "cuda":
                # a spawned child shares its parent's resource tracker, so the block's registration is the owner's:
                # the reader must not unregister it (an engine in a process of its own, as under Ray, must)
                weight_sync._CREATED.add(handles["name"])
            got: List[Tuple[str, torch.Tensor]] = []
            read = open_ipc(handles, lambda named: got.extend((n, t.clone()) for n, t in named))
            queue.put({"read": read, "loaded": fingerprint(iter(got)), "device": str(got[0][1].device) if got else ""})
    except BaseException as e:  # the parent reports it as the check's failure
        queue.put({"error": f"{type(e).__name__}: {e}"})


def _result_of(proc: Any, q: Any, timeout_s: float) -> Dict[str, Any]:
    """The child's message; a child that died or hung is a failure named as such, found within a second of it."""
    import queue

    deadline = time.time() + timeout_s
    while time.time() < deadline:
        try:
            return q.get(timeout=1.0)
        except queue.Empty:
            if not proc.is_alive():
                try:
                    return q.get(timeout=1.0)
                except queue.Empty:
                    return {"error": f"it exited with code {proc.exitcode} and sent nothing"}
    return {"error": f"it sent nothing in {timeout_s:.0f} s"}


def check_ipc(ctx: Dict[str, Any]) -> str:
    """Three buckets, as a sync of whole layers sends them: each exported, opened by another process on the same
    device, answered, then freed before the next (whose buffer the allocator may place where the last one was)."""
    import torch.multiprocessing as mp

    from embrl.learner.weight_sync import IpcExport, combine_fingerprints, param_meta, plan_buckets

    device = ctx["device"]
    g = torch.Generator().manual_seed(1)
    params = [(f"layers.{i}.weight", torch.randn(64, 32, generator=g).to(torch.bfloat16 if i % 2 else torch.float32).to(device))
              for i in range(6)]
    meta = param_meta(params)
    plan = plan_buckets(meta, 2 * 64 * 32 * 4)
    mpc = mp.get_context("spawn")
    requests, q = mpc.Queue(), mpc.Queue()
    proc = mpc.Process(target=ipc_child, args=(requests, device, q))
    proc.start()
    sent, read, loaded, kind, where = [], [], [], "", ""
    try:
        for b in plan:
            export = IpcExport(iter([params[i] for i in b]), device, [meta[i] for i in b])
            try:
                kind = export.handles["kind"]
                requests.put(export.handles)
                got = _result_of(proc, q, timeout_s=180)
            finally:
                export.release()
            assert "error" not in got, f"the receiving process failed: {got.get('error')}"
            sent.append(export.fingerprint.hexdigest())
            read.append(got["read"])
            loaded.append(got["loaded"])
            where = got["device"]
        requests.put(None)
    finally:
        proc.join(timeout=60)
        if proc.is_alive():
            proc.kill()
    want = combine_fingerprints(sent)
    assert combine_fingerprints(read) == want == combine_fingerprints(loaded), \
        f"fingerprints differ: sent {sent}, read {read}, loaded {loaded}"
    return f"{kind} -> {where}: {len(plan)} buckets in turn, fingerprint {want}"


def check_attention(ctx: Dict[str, Any]) -> str:
    from embrl.models.processor import load_processor
    from embrl.models.tiny import load_model
    from embrl.rollout.hf import prompt_inputs

    device = ctx["device"]
    flash = device == "cuda" and importlib.util.find_spec("flash_attn") is not None
    impl = "flash_attention_2" if flash else "sdpa"
    dtype = "bfloat16" if device == "cuda" else "float32"  # flash attention runs in half precision only
    proc = load_processor(ctx["model"], learner_cfg(dtype).model)
    inputs = {k: v.to(device) for k, v in prompt_inputs(proc, vl_message(ctx["image"])).items()}
    outs = {}
    for name in (impl, "eager"):
        model = load_model(ctx["model"], dtype, name).to(device).eval()
        active = getattr(model.config, "_attn_implementation", name)
        assert active == name, f"asked for {name}, the model runs {active}"
        with torch.no_grad():
            outs[name] = model(**inputs).logits.float().cpu()
        del model
    diff = float((outs[impl] - outs["eager"]).abs().max())
    assert torch.isfinite(outs[impl]).all(), f"{impl} forward gave non-finite logits"
    tol = 0.1 if dtype == "bfloat16" else 1e-3
    assert diff < tol, f"{impl} vs eager logits differ by {diff:.3g}"
    return f"{impl} ({dtype}): max |dlogit| vs eager {diff:.2e}"


def estimated_round_mib(cfg: Any, path: str, samples: List[Any], dtype: str) -> float:
    """`embrl config memory`'s learner-rank estimate (embrl/memory_model.py) for this round: one rank, no ZeRO, its
    longest sample, no weight sync."""
    from embrl.memory_model import DTYPE_BYTES, learner_rank, model_shape

    tokens = max(len(s.prompt_ids) + len(s.response_ids) for s in samples)
    logit_tokens = max(len(s.response_ids) for s in samples)
    parts = learner_rank(cfg, model_shape(path), 1, tokens, logit_tokens, cfg.rft.micro_train_batch_size, 0, DTYPE_BYTES[dtype],
                         cfg.model.gradient_checkpointing)
    parts.pop("sync_buffers")
    return sum(parts.values()) / 2**20


def check_peak_memory(ctx: Dict[str, Any]) -> str:
    """The learner round's measured peak against the memory model's estimate: an estimate under half the measured
    peak would let `embrl train` accept a config that cannot fit."""
    est = ctx.get("estimate")
    if ctx["device"] != "cuda":
        raise Skip("torch.cuda.max_memory_allocated needs a GPU" + ("" if est is None else f"; the memory model estimates {est:.1f} MiB"))
    peak = ctx.get("peak")
    if peak is None or est is None:
        raise Skip("the learner check did not run to its end")
    assert peak > 0, "no CUDA memory was allocated"
    assert est >= peak / 2, f"the memory model estimates {est:.1f} MiB for a round that peaked at {peak:.1f} MiB"
    return f"{peak:.1f} MiB, memory model {est:.1f} MiB ({est / peak:.2f}x; {ctx['peak_params'] / 1e6:.2f}M params, batch {len(ctx['samples'])})"


CHECKS: List[Tuple[str, Callable[[Dict[str, Any]], str]]] = [
    ("learner_bf16_torch", check_learner_bf16),
    ("deepspeed_zero3_1rank", check_deepspeed_zero3),
    ("hf_engine_logprobs", check_hf_engine_logprobs),
    ("mrope_image_positions", check_mrope),
    ("image_processor_backends", check_image_processors),
    ("ipc_weight_path", check_ipc),
    ("attention_impl", check_attention),
    ("peak_memory_train_round", check_peak_memory),
]


# ---------------------------------------------------------------------------------------------- driver
def run_checks(device: str, workdir: str, only: Optional[List[str]] = None) -> List[Dict[str, Any]]:
    rows: List[Dict[str, Any]] = []
    t0 = time.time()
    ctx: Dict[str, Any] = {"device": device}
    try:
        ctx["model"] = build_vl_model(workdir)
        ctx["image"] = observation(workdir)
        ctx["samples"] = vl_samples(ctx["model"], ctx["image"])
    except ImportError as e:  # this machine lacks a package the tiny VL model needs: carry its wheel
        return [{"check": "setup", "result": "FAIL", "figure": f"{e} (carry its wheel)", "seconds": round(time.time() - t0, 1)}]
    except Exception as e:
        return [{"check": "setup", "result": "FAIL", "figure": f"{type(e).__name__}: {e}", "seconds": round(time.time() - t0, 1)}]
    for name, fn in CHECKS:
        if only and name not in only:
            continue
        t = time.time()
        try:
            result, figure = "PASS", fn(ctx)
        except Skip as e:
            result, figure = "SKIP", str(e)
        except Exception as e:
            result, figure = "FAIL", f"{type(e).__name__}: {e}"
            traceback.print_exc(file=sys.stderr)
        rows.append({"check": name, "result": result, "figure": figure, "seconds": round(time.time() - t, 1)})
        if device == "cuda":
            torch.cuda.empty_cache()
    return rows


def format_table(rows: List[Dict[str, Any]]) -> str:
    cells = [ROWS_HEADER] + [(r["check"], r["result"], r["figure"], f"{r['seconds']:.1f}") for r in rows]
    widths = [max(len(c[i]) for c in cells) for i in range(4)]
    line = lambda c: "| " + " | ".join(x.ljust(w) for x, w in zip(c, widths)) + " |"  # noqa: E731
    return "\n".join([line(cells[0]), "|" + "|".join("-" * (w + 2) for w in widths) + "|"] + [line(c) for c in cells[1:]])


def main(argv: Optional[List[str]] = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m embrl.gpucheck", description=__doc__.split("\n\n")[0])
    ap.add_argument("--device", choices=("cuda", "cpu"), default="cuda" if torch.cuda.is_available() else None,
                    help="cuda (the default when a GPU is visible) or cpu (the CPU stand-ins)")
    ap.add_argument("--only", default="", help="comma-separated check names (default: all)")
    ap.add_argument("--json", default=None, help="also write the rows to this file as JSON")
    ap.add_argument("--assert-no-imports", default="", metavar="MODS",
                    help="comma-separated modules (e.g. ray,omegaconf,vllm) that must not have been imported at exit")
    args = ap.parse_args(argv)
    if args.device is None:
        ap.error("--device: no GPU is visible (torch.cuda.is_available() is False); pass --device cpu for the CPU stand-ins")
    if args.device == "cuda" and not torch.cuda.is_available():
        ap.error("--device cuda: torch.cuda.is_available() is False")
    names = [n for n, _ in CHECKS]
    only = [s for s in args.only.split(",") if s]
    unknown = [s for s in only if s not in names]
    if unknown:
        ap.error(f"--only: unknown check(s) {unknown}; known: {names}")
    from transformers.utils import logging as hf_logging

    hf_logging.disable_progress_bar()  # the table is the output
    # DeepSpeed picks its accelerator from this at import; the Makefile (and CPU CI) set it to cpu
    os.environ["DS_ACCELERATOR"] = args.device
    t0 = time.time()
    with tempfile.TemporaryDirectory(prefix="embrl-gpucheck-") as workdir:
        rows = run_checks(args.device, workdir, only)
    dev = torch.cuda.get_device_name(0) if args.device == "cuda" else "cpu"
    print(f"embrl gpu-check on {dev} (torch {torch.__version__}), {time.time() - t0:.0f} s")
    print(format_table(rows))
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"device": dev, "rows": rows}, f, indent=2)
    rc = 1 if any(r["result"] == "FAIL" for r in rows) else 0
    banned = [m for m in args.assert_no_imports.split(",") if m]
    leaked = [m for m in banned if m in sys.modules]
    if leaked:
        print(f"error: these modules were imported and must not be: {leaked}", file=sys.stderr)
        rc = 3
    return rc


if __name__ == "__main__":
    sys.exit(main())
