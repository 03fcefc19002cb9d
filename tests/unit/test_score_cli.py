import json
import os
import subprocess
import sys

import pytest

from tests.conftest import CONFIGS, ROOT

PERFECT = json.dumps({"reasoning_and_reflection": "", "visual_state_description": "", "language_plan": "",
                      "executable_plan": [{"action_id": 26, "action_name": "goto dresser"}]})


def _run(tmp_path, lines, *extra):
    inp, out = tmp_path / "in.jsonl", tmp_path / "out.jsonl"
    inp.write_text("\n".join(lines) + "\n")
    p = subprocess.run([sys.executable, "-m", "launch.cli", "score", "--input", str(inp), "--out", str(out), *extra],
                       cwd=ROOT, capture_output=True, text=True)
    assert p.returncode == 0, p.stderr
    return p, [json.loads(x) for x in out.read_text().splitlines()]


def test_score_rows_groups_filter_and_bad_lines(tmp_path):
    gold = ["goto dresser"]
    rows = [json.dumps({"response": PERFECT, "label": gold, "group": "a"}),
            json.dumps({"response": "broken", "label": gold, "group": "a"}),
            "{not json",
            json.dumps({"response": PERFECT}),
            json.dumps({"response": PERFECT, "label": gold, "group": "b"}),
            json.dumps({"response": PERFECT, "label": gold, "group": "b"})]
    p, out = _run(tmp_path, rows)
    assert len(out) == 4
    assert [r["reward"] for r in out] == pytest.approx([1.5, 0.0, 1.5, 1.5])
    assert out[0]["advantage"] > 0 > out[1]["advantage"] and out[2]["advantage"] == 0.0
    assert [r["group_kept"] for r in out] == [True, True, False, False]  # group b: every response full-match
    assert "in.jsonl:3: not JSON" in p.stderr and "in.jsonl:4: missing field 'label'" in p.stderr
    summary = json.loads(p.stdout)
    assert summary["filter_pass_rate"] == 0.5 and summary["reasons"] == {"ok": 3, "parse_error": 1}


def test_score_uses_the_release_preset(tmp_path):
    two = json.dumps({"reasoning_and_reflection": "", "visual_state_description": "", "language_plan": "",
                      "executable_plan": [{"action_id": 26, "action_name": "goto dresser"}, {"action_id": 6, "action_name": "goto bed"}]})
    row = json.dumps({"response": two, "label": "['goto dresser']"})
    _, paper = _run(tmp_path, [row], "--config", os.path.join(CONFIGS, "rft_paper.yaml"))
    _, release = _run(tmp_path, [row], "--config", os.path.join(CONFIGS, "rft_paper_release.yaml"))
    assert paper[0]["accuracy_reward"] == pytest.approx(1.0) and release[0]["accuracy_reward"] == pytest.approx(0.75)
