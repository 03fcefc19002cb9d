"""Outputs that replace what was there only on purpose and only whole (model tiny / import-gguf --replace), that
never write through a planted link (score --out, plot --out), that are always valid JSON (a reward file's NaN), and
plot inputs that are unreadable: one `error: ...` line or a warning, never a traceback. Driven in-process through
launch.cli.main with a model small enough to build in seconds."""

import hashlib
import json
import math
import os
import shutil

import pytest

from tests.cli_run import assert_clean, run

PERFECT = json.dumps({"reasoning_and_reflection": "", "visual_state_description": "", "language_plan": "",
                      "executable_plan": [{"action_id": 26, "action_name": "goto dresser"}]})
GOOD_ROW = json.dumps({"response": PERFECT, "label": ["goto dresser"]})
SMALL = ["model.tiny.vocab_size=300", "model.tiny.hidden_size=64", "model.tiny.num_attention_heads=2",
         "model.tiny.num_key_value_heads=1", "model.tiny.intermediate_size=64", "model.tiny.num_hidden_layers=1",
         "model.tiny.max_position_embeddings=256", "model.tiny.vision_depth=1", "model.tiny.vision_hidden_size=32",
         "model.tiny.vision_num_heads=1", "model.tiny.vision_intermediate_size=32", "model.tiny.tokenizer_corpus_trajectories=5"]




def strict_json(text):
    """json.loads that refuses NaN / Infinity, as any other JSON reader does."""
    def refuse(name):
        raise ValueError(f"{name} in output")
    return json.loads(text, parse_constant=refuse)


def digest(d):
    """name -> sha256 of every file under d."""
    out = {}
    for root, _, files in os.walk(d):
        for n in files:
            p = os.path.join(root, n)
            out[os.path.relpath(p, d)] = hashlib.sha256(open(p, "rb").read()).hexdigest()
    return out


def leftovers(parent, name):
    return [n for n in os.listdir(parent) if n.startswith(f".{name}.")]


# ------------------------------------------------------------------------------------------- model tiny

@pytest.fixture(scope="module")
def vl_model(tmp_path_factory):
    d = tmp_path_factory.mktemp("tinyvl") / "m"
    rc, _, err = run("model", "tiny", "--kind", "qwen2_5_vl", "--out", d, *SMALL)
    assert_clean(rc, err, {0})
    assert (d / "preprocessor_config.json").is_file() and (d / "config.json").is_file()
    return d


def test_tiny_onto_a_model_is_refused_without_replace_and_replaces_it_whole_with_it(vl_model, tmp_path):
    d = tmp_path / "m"
    shutil.copytree(vl_model, d)
    (d / "notes.txt").write_text("mine")
    before = digest(d)
    rc, _, err = run("model", "tiny", "--kind", "qwen2", "--out", d, *SMALL)
    assert_clean(rc, err, {2})
    assert f"{d} is not empty (holds a model); pass --replace to replace it" in err
    assert digest(d) == before

    rc, out, err = run("model", "tiny", "--kind", "qwen2", "--out", d, "--replace", *SMALL)
    assert_clean(rc, err, {0})
    names = set(os.listdir(d))
    # no file of the VL model survives: no image processor, no stray file, a text model's config
    assert "preprocessor_config.json" not in names and "notes.txt" not in names
    assert json.load(open(d / "config.json"))["model_type"] == "qwen2"
    assert json.load(open(d / "embrl_model.json"))["kind"] == "qwen2"
    assert leftovers(tmp_path, "m") == []


def test_an_interrupted_replace_leaves_the_old_model_intact(vl_model, tmp_path, monkeypatch):
    from embrl.models import tiny

    d = tmp_path / "m"
    shutil.copytree(vl_model, d)
    before = digest(d)

    def interrupted(kind, out_dir, *a):
        open(os.path.join(out_dir, "config.json"), "w").write("{half")
        raise KeyboardInterrupt

    monkeypatch.setattr(tiny, "_build", interrupted)
    rc, _, err = run("model", "tiny", "--kind", "qwen2", "--out", d, "--replace", *SMALL)
    assert_clean(rc, err, {130})
    assert digest(d) == before and leftovers(tmp_path, "m") == []


def test_tiny_out_that_is_a_file_or_holds_other_files(tmp_path):
    f = tmp_path / "file"
    f.write_text("x")
    rc, _, err = run("model", "tiny", "--kind", "qwen2", "--out", f, "--replace", *SMALL)
    assert_clean(rc, err, {2})
    assert f"{f} is a file, not a directory" in err and f.read_text() == "x"
    other = tmp_path / "home"
    other.mkdir()
    (other / "thesis.tex").write_text("years")
    for extra in ([], ["--replace"]):  # --replace replaces a model, never a directory of other files
        rc, _, err = run("model", "tiny", "--kind", "qwen2", "--out", other, *extra, *SMALL)
        assert_clean(rc, err, {2})
        assert "is not empty and holds no model" in err
    assert os.listdir(other) == ["thesis.tex"]


def test_tiny_corpus_that_is_not_json_lines_is_named(tmp_path):
    bad = tmp_path / "corpus.jsonl"
    bad.write_bytes(b'{"anns": [{"task_desc": "put a mug", "high_descs": ["go", 5]}]}\n\xff\xfe garbage\n')
    rc, _, err = run("model", "tiny", "--kind", "qwen2", "--out", tmp_path / "m", "--corpus", bad, *SMALL)
    assert_clean(rc, err, {2})
    assert f"{bad}:2: not a JSON trajectory row" in err and not (tmp_path / "m").exists()


def test_tiny_corpus_that_does_not_exist_is_named(tmp_path):
    """Before, the tokenizer was trained on the built-in corpus alone and the command reported success."""
    missing = tmp_path / "nope.jsonl"
    rc, _, err = run("model", "tiny", "--kind", "qwen2", "--out", tmp_path / "m", "--corpus", missing, *SMALL)
    assert_clean(rc, err, {2})
    assert f"--corpus {missing}: no such file" in err and not (tmp_path / "m").exists()


def test_tiny_head_dim_below_32_is_a_config_error(tmp_path):
    rc, _, err = run("model", "tiny", "--kind", "qwen2", "--out", tmp_path / "m", *SMALL, "model.tiny.num_attention_heads=4")
    assert_clean(rc, err, {2})
    assert "head_dim" in err and "64/4" in err and not (tmp_path / "m").exists()


# ------------------------------------------------------------------------------------------- import-gguf

def test_import_gguf_refuses_a_model_dir_and_replaces_it_whole(vl_model, tmp_path, monkeypatch):
    from embrl.models import gguf_import

    d = tmp_path / "m"
    shutil.copytree(vl_model, d)
    before = digest(d)
    rc, _, err = run("model", "import-gguf", "--out", d, "--gguf", tmp_path / "no.gguf")
    assert_clean(rc, err, {2})  # refused before reading the GGUF (minutes for a real one)
    assert "is not empty (holds a model); pass --replace" in err and digest(d) == before
    rc, _, err = run("model", "import-gguf", "--out", d, "--gguf", tmp_path / "no.gguf", "--replace")
    assert_clean(rc, err, {3})
    assert "GGUF file not found" in err and digest(d) == before and leftovers(tmp_path, "m") == []

    def fake_import(out_dir, gguf_path, final_dir):
        open(os.path.join(out_dir, "config.json"), "w").write('{"model_type": "llama"}')
        return {"kind": "llama", "probe_tokens": 3}

    monkeypatch.setattr(gguf_import, "_import", fake_import)
    rc, _, err = run("model", "import-gguf", "--out", d, "--gguf", tmp_path / "no.gguf", "--replace")
    assert_clean(rc, err, {0})
    assert os.listdir(d) == ["config.json"] and leftovers(tmp_path, "m") == []
    f = tmp_path / "file"
    f.write_text("x")
    rc, _, err = run("model", "import-gguf", "--out", f)
    assert_clean(rc, err, {2})
    assert "is a file, not a directory" in err and f.read_text() == "x"


# ------------------------------------------------------------------------------------------- score

def _score(tmp_path, lines, *extra, out=None):
    inp = tmp_path / "in.jsonl"
    inp.write_text("".join(x + "\n" for x in lines), encoding="utf-8")
    out = out or tmp_path / "out.jsonl"
    rc, stdout, err = run("score", "--input", inp, "--out", out, *extra)
    return rc, stdout, err, out


def test_score_out_replaces_a_planted_link_and_never_writes_through_it(tmp_path):
    outside = tmp_path / "outside.txt"
    outside.write_text("keep me\n")
    out = tmp_path / "out.jsonl"
    os.symlink(outside, out)
    rc, _, err, _ = _score(tmp_path, [GOOD_ROW], out=out)
    assert_clean(rc, err, {0})
    assert outside.read_text() == "keep me\n"
    assert not out.is_symlink() and out.is_file()
    assert strict_json(out.read_text())["reward"] == pytest.approx(1.5)


@pytest.mark.parametrize("values, why", [
    ("[float('nan'), 1.0]", "nan"),
    ("[float('inf'), 1.0]", "inf"),
    ("torch.tensor([float('-inf'), 1.0])", "-inf"),
    ("[None, 1.0]", "not a number (NoneType"),
    ("['abc', 1.0]", "not a number (str"),
    ("[1e300, 1.0]", "1e+300"),
    ("[[1, 2], 1.0]", "not a number (list"),
])
def test_a_reward_file_value_that_is_not_a_finite_number_scores_0_and_the_output_stays_json(tmp_path, values, why):
    f = tmp_path / "r.py"
    f.write_text(f"import torch\ndef reward_func(q, p, l):\n    print('debug from the user')\n    return {{'rewards': {values}}}\n")
    rc, stdout, err, out = _score(tmp_path, [GOOD_ROW, GOOD_ROW], f"reward.reward_file={f}")
    assert_clean(rc, err, {0})
    rows = [strict_json(x) for x in out.read_text().splitlines()]  # JSON that any reader accepts
    assert [r["reward"] for r in rows] == [0.0, 1.0]
    assert why in rows[0]["reward_error"] and "reward_error" not in rows[1]
    assert f"in.jsonl:1: 'reward.reward_file' {f}: rewards[0] is" in err and why in err
    summary = strict_json(stdout)  # the user's print went to stderr, not into the summary
    assert summary["reward_errors"] == 1 and summary["bad_rows"] == 0 and summary["reward_mean"] == 0.5
    assert "debug from the user" in err and "scores[0]" not in err  # one warning for one value


@pytest.mark.parametrize("body, needle", [
    ("def reward_func(q, p, l):\n    return None\n", "must return a dict"),
    ("def reward_func(q, p, l):\n    return 'high'\n", "must return a dict"),
    ("def reward_func(q, p, l):\n    return {'rewards': 'high'}\n", "returned str as rewards"),
    ("def reward_func(q, p, l):\n    return {'rewards': 3.0}\n", "returned float as rewards"),
    ("def reward_func(q, p, l):\n    return {'rewards': [1.0, 1.0], 'extra_logs': [1]}\n", "as 'extra_logs'"),
    ("import sys\ndef reward_func(q, p, l):\n    sys.exit(4)\n", "SystemExit: 4"),
    ("def reward_func(q, p, l):\n    raise ValueError('no')\n", "ValueError: no"),
])
def test_a_reward_file_that_raises_or_returns_no_rewards_is_one_error_line(tmp_path, body, needle):
    f = tmp_path / "r.py"
    f.write_text(body)
    out = tmp_path / "out.jsonl"
    out.write_text("previous\n")
    rc, _, err, _ = _score(tmp_path, [GOOD_ROW, GOOD_ROW], f"reward.reward_file={f}", out=out)
    assert_clean(rc, err, {2})
    assert str(f) in err and needle in err and out.read_text() == "previous\n"


def test_a_nan_in_an_input_row_is_refused_not_written_back(tmp_path):
    rc, stdout, err, out = _score(tmp_path, [GOOD_ROW, '{"response": "x", "label": [], "extra": NaN}'])
    assert_clean(rc, err, {0})
    assert "in.jsonl:2: not JSON (NaN is not valid JSON)" in err
    assert len(out.read_text().splitlines()) == 1 and strict_json(stdout)["bad_rows"] == 1


def test_training_reward_call_zeroes_a_nan_with_a_warning(tmp_path, capsys):
    from embrl.reward import call_reward_func

    res = call_reward_func(lambda q, p, labels: {"rewards": [float("nan"), 2.0], "extra_logs": {"x": [1.0, float("inf")]}},
                           ["a", "b"], ["", ""], [[], []])
    assert res["rewards"] == [0.0, 2.0] and res["scores"] == [0.0, 2.0] and res["x"] == [1.0, 0.0]
    err = capsys.readouterr().err
    assert "warning: 'reward.reward_file': query 0 of 2: rewards[0] is nan" in err
    assert "warning: 'reward.reward_file': extra_logs['x'][1] of 2 is inf (not a finite number" in err and "logged as 0" in err
    assert all(math.isfinite(v) for vals in res.values() for v in vals)


# ------------------------------------------------------------------------------------------- plot

ROWS = [{"step": 1, "train/reward": 0.5}, {"step": 2, "train/reward": 0.6}, {"step": 3, "train/reward": 0.7}]


def _logdir(tmp_path, content):
    d = tmp_path / "run"
    d.mkdir(exist_ok=True)
    if isinstance(content, bytes):
        (d / "metrics.jsonl").write_bytes(content)
    else:
        (d / "metrics.jsonl").write_text(content)
    return d


def test_plot_out_replaces_a_planted_link(tmp_path):
    d = _logdir(tmp_path, "".join(json.dumps(r) + "\n" for r in ROWS))
    outside = tmp_path / "outside.png"
    outside.write_bytes(b"keep")
    out = tmp_path / "o.png"
    os.symlink(outside, out)
    rc, stdout, err = run("plot", "--logdir", d, "--out", out)
    assert_clean(rc, err, {0})
    assert outside.read_bytes() == b"keep" and not out.is_symlink()
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and out.stat().st_size > 10_000
    assert leftovers(tmp_path, "o.png") == []


def test_plot_skips_bad_lines_and_non_finite_values_with_one_warning_each(tmp_path):
    from embrl.plot import read_series

    lines = [json.dumps(ROWS[0]), "{torn", '{"step": 2, "train/reward": NaN, "train/x": Infinity}', "[1, 2]",
             '{"step": "two", "train/reward": 1}', json.dumps(ROWS[2])]
    d = _logdir(tmp_path, "\n".join(lines) + "\n")
    rc, _, err = run("plot", "--logdir", d, "--out", tmp_path / "o.png")
    assert_clean(rc, err, {0})
    assert f"warning: {d}/metrics.jsonl: skipped 3 unreadable line(s) (first: line 2: not JSON (JSONDecodeError))" in err
    assert "skipped 2 NaN or infinite value(s)" in err
    assert (tmp_path / "o.png").stat().st_size > 10_000
    assert read_series(str(d)) == {"train/reward": [(1, 0.5), (3, 0.7)]}


@pytest.mark.parametrize("content, needle", [
    ("{torn\nnot json\n", "holds no metric rows"),
    (b"\x00\xff\xfe\x89PNG\r\n\x1a\n\x00\x00", "holds no metric rows"),
    ("", "holds no metric rows"),
    ('{"step": 1, "train/reward": NaN}\n', "holds no metric rows"),
    ("[" * 100_000 + "\n", "holds no metric rows"),
])
def test_plot_of_metrics_with_no_readable_row_is_one_error_line(tmp_path, content, needle):
    d = _logdir(tmp_path, content)
    rc, _, err = run("plot", "--logdir", d, "--out", tmp_path / "o.png")
    assert_clean(rc, err, {2})
    assert f"{d}/metrics.jsonl" in err and needle in err and not (tmp_path / "o.png").exists()


def test_plot_logdir_missing_or_metrics_a_directory(tmp_path):
    rc, _, err = run("plot", "--logdir", tmp_path / "nope", "--out", tmp_path / "o.png")
    assert_clean(rc, err, {2})
    assert f"--logdir {tmp_path / 'nope'} does not exist" in err
    (tmp_path / "run" / "metrics.jsonl").mkdir(parents=True)
    rc, _, err = run("plot", "--logdir", tmp_path / "run", "--out", tmp_path / "o.png")
    assert_clean(rc, err, {2})
    assert f"{tmp_path / 'run' / 'metrics.jsonl'} is a directory" in err
    empty = tmp_path / "empty"
    empty.mkdir()
    rc, _, err = run("plot", "--logdir", empty, "--out", tmp_path / "o.png")
    assert_clean(rc, err, {2})
    assert f"no metrics.jsonl or TensorBoard scalars under {empty}" in err


@pytest.mark.parametrize("content, needle", [
    (None, "does not exist"),
    ("{not json", "is not JSON"),
    (b"\xff\xfe\x00", "is not JSON"),
    ("[" * 100_000, "is not JSON"),
    ("[1, 2]", "must be a JSON object of run"),
    ('{"run": [1, 2]}', "must be a JSON object of run"),
    ('{"run": {"train/accuracy_rewards": 5}}', "must be a list of [step, value] pairs"),
    ('{"run": {"train/accuracy_rewards": [[1, 2, 3]]}}', "must be a list of [step, value] pairs"),
    ('{"run": {"train/other": [[1, 2]]}}', "holds none of train/accuracy_rewards"),
    ('{"run": {"train/accuracy_rewards": [[1, NaN]]}}', "holds none of train/accuracy_rewards"),
])
def test_plot_reference_unreadable_or_of_the_wrong_shape(tmp_path, content, needle):
    d = _logdir(tmp_path, "".join(json.dumps(r) + "\n" for r in ROWS))
    ref = tmp_path / "ref.json"
    if isinstance(content, bytes):
        ref.write_bytes(content)
    elif content is not None:
        ref.write_text(content)
    rc, _, err = run("plot", "--logdir", d, "--out", tmp_path / "o.png", "--reference", ref)
    assert_clean(rc, err, {2})
    assert f"--reference {ref}" in err and needle in err and not (tmp_path / "o.png").exists()


def test_plot_reference_that_fits_is_drawn_and_labels_and_format_are_checked(tmp_path):
    d = _logdir(tmp_path, "".join(json.dumps(r) + "\n" for r in ROWS))
    ref = tmp_path / "ref.json"
    ref.write_text(json.dumps({"run_2025": {"train/accuracy_rewards": [[i, i / 10] for i in range(20)], "other": 1}}))
    rc, _, err = run("plot", "--logdir", d, "--out", tmp_path / "o.png", "--reference", ref)
    assert_clean(rc, err, {0})
    assert (tmp_path / "o.png").stat().st_size > 10_000
    rc, _, err = run("plot", "--logdir", d, "--logdir", d, "--out", tmp_path / "p.png", "--labels", "one")
    assert_clean(rc, err, {2})
    assert "--labels gives 1 label(s) for 2 --logdir" in err
    rc, _, err = run("plot", "--logdir", d, "--out", tmp_path / "o.xyz")
    assert_clean(rc, err, {2})
    assert "o.xyz: an image type matplotlib cannot write (xyz)" in err and not (tmp_path / "o.xyz").exists()


@pytest.mark.parametrize("kind, extra, needle", [
    ("qwen2", ["model.tiny.num_key_value_heads=3"], "num_attention_heads=2 must be a multiple of num_key_value_heads=3"),
    # head_dim 34: built, then the first image's forward pass failed with a tensor size mismatch
    ("qwen2_5_vl", ["model.tiny.vision_hidden_size=34", "model.tiny.vision_num_heads=1"], "vision_hidden_size=34 must be"),
])
def test_tiny_head_counts_that_build_but_cannot_run_are_config_errors(tmp_path, kind, extra, needle):
    rc, _, err = run("model", "tiny", "--kind", kind, "--out", tmp_path / "m", *SMALL, *extra)
    assert_clean(rc, err, {2})
    assert needle in err and not (tmp_path / "m").exists()
