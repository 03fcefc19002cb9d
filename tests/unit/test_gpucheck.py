"""`python -m embrl.gpucheck --device cpu`: the prepared GPU check with its CPU stand-ins (gloo for NCCL, shared memory
for CUDA IPC), run as the GPU machine runs it, in a process that must never import Ray, omegaconf or vLLM (that
machine has none of them) although all three are importable here."""

import dataclasses
import importlib.util
import json
import math
import re
import subprocess
import sys

from embrl import config as schema
from embrl import gpucheck
from tests.conftest import ROOT

CHECKS = ["learner_bf16_torch", "deepspeed_zero3_1rank", "hf_engine_logprobs", "mrope_image_positions", "image_processor_backends",
          "ipc_weight_path", "attention_impl", "peak_memory_train_round"]


def _run(tmp_path, *args, timeout=420):
    out = tmp_path / "rows.json"
    p = subprocess.run([sys.executable, "-m", "embrl.gpucheck", "--device", "cpu", "--json", str(out), *args],
                       cwd=ROOT, capture_output=True, text=True, timeout=timeout)
    return p, (json.loads(out.read_text()) if out.exists() else None)


def _numbers(text):
    return [float(x) for x in re.findall(r"(?<![\w.])[-+]?(?:\d+\.?\d*(?:e[-+]?\d+)?|nan|inf)(?![\w])", text, re.I)]


def test_cpu_run_passes_every_check_and_never_imports_ray_omegaconf_vllm(tmp_path):
    assert all(importlib.util.find_spec(m) for m in ("ray", "omegaconf"))  # so the assertion below means something
    p, got = _run(tmp_path, "--assert-no-imports", "ray,omegaconf,vllm")
    assert p.returncode == 0, p.stdout + p.stderr[-3000:]
    rows = {r["check"]: r for r in got["rows"]}
    assert list(rows) == CHECKS
    for r in rows.values():
        assert r["result"] in ("PASS", "SKIP"), r
        assert r["figure"].strip() and math.isfinite(r["seconds"])
        if r["result"] == "PASS":
            nums = _numbers(r["figure"])
            assert nums and all(math.isfinite(x) for x in nums), r
    # the table printed is the rows written
    assert all(re.search(rf"\| {name}\s+\| {rows[name]['result']}", p.stdout) for name in CHECKS)
    learner = rows["learner_bf16_torch"]["figure"]
    assert learner.startswith("bfloat16:")  # this CPU computes in bf16
    dw = float(re.search(r"max \|dw\| (\S+)", learner).group(1))
    assert dw > 0
    lp = float(re.search(r"max \|dlogp\| (\S+)", rows["hf_engine_logprobs"]["figure"]).group(1))
    assert lp < 2e-3
    mrope = rows["mrope_image_positions"]["figure"]
    assert mrope.startswith("bfloat16: rope offset -12,")  # 16 image tokens in 4 rows of positions
    assert float(re.search(r"max \|dlogp\| vs model (\S+)", mrope).group(1)) < 2e-2
    if not importlib.util.find_spec("torchvision"):  # the CPU machines: only the PIL backend exists
        assert rows["image_processor_backends"]["result"] == "SKIP" and "torchvision" in rows["image_processor_backends"]["figure"]
    assert rows["ipc_weight_path"]["figure"].startswith("shm -> cpu")
    assert rows["attention_impl"]["figure"].startswith("sdpa (float32)")
    peak = rows["peak_memory_train_round"]
    assert peak["result"] == "SKIP" and peak["figure"].startswith("torch.cuda.max_memory_allocated needs a GPU; the memory model estimates ")
    assert 1 < float(re.search(r"estimates (\S+) MiB", peak["figure"]).group(1)) < 200  # the tiny VL model's round, estimated
    if importlib.util.find_spec("deepspeed"):
        assert rows["deepspeed_zero3_1rank"]["result"] == "PASS" and rows["deepspeed_zero3_1rank"]["figure"].startswith("gloo")


def test_a_banned_import_fails_the_run(tmp_path):
    p, got = _run(tmp_path, "--only", "attention_impl", "--assert-no-imports", "torch,omegaconf")
    assert p.returncode == 3 and "['torch']" in p.stderr
    assert [r["result"] for r in got["rows"]] == ["PASS"]


def test_unknown_check_and_missing_gpu_are_usage_errors(tmp_path):
    p, _ = _run(tmp_path, "--only", "flash")
    assert p.returncode == 2 and "unknown check(s) ['flash']" in p.stderr
    if not gpucheck.torch.cuda.is_available():
        p = subprocess.run([sys.executable, "-m", "embrl.gpucheck", "--device", "cuda"], cwd=ROOT, capture_output=True, text=True)
        assert p.returncode == 2 and "torch.cuda.is_available() is False" in p.stderr


def test_config_stand_ins_use_the_schemas_names_and_defaults():
    """The namespaces gpucheck builds instead of loading a config hold fields of the real schema only."""
    sections = {"model": schema.ModelConfig, "rollout": schema.RolloutConfig, "learner": schema.LearnerConfig,
                "rft": schema.RFTConfig}
    cfg = gpucheck.learner_cfg("bfloat16")
    for name, cls in sections.items():
        fields = {f.name for f in dataclasses.fields(cls)}
        extra = set(vars(getattr(cfg, name))) - fields
        assert not extra, f"{name}: {extra} are not config keys"
    defaults = dataclasses.asdict(schema.TinyModelConfig())
    mine = vars(gpucheck.tiny_size())
    assert set(mine) == set(defaults)
    assert {k: v for k, v in mine.items() if k != "tokenizer_corpus_trajectories"} == \
           {k: v for k, v in defaults.items() if k != "tokenizer_corpus_trajectories"}


def test_table_format():
    rows = [{"check": "a", "result": "PASS", "figure": "1.5 MiB", "seconds": 0.5},
            {"check": "long_name", "result": "SKIP", "figure": "no deepspeed", "seconds": 0.0}]
    lines = gpucheck.format_table(rows).splitlines()
    assert lines[0].split("|")[1:-1] == [" check     ", " result ", " figure       ", " seconds "]
    assert lines[2] == "| a         | PASS   | 1.5 MiB      | 0.5     |"
    assert len({len(x) for x in lines}) == 1
