"""`embrl plot`: series read from a run's metrics.jsonl (a step that generated nothing has no *_original point)."""

import json

from embrl.plot import PANELS, plot, read_series


def test_series_skip_steps_without_generation_and_the_png_is_drawn(tmp_path):
    rows = [{"step": 1, "train/reward": 0.5, "train/format_rewards": 0.3, "train/format_rewards_original": 0.2, "train/accuracy_rewards_original": 0.1},
            {"step": 2, "train/reward": 0.6, "train/format_rewards": 0.35},
            {"step": 3, "train/reward": 0.7, "train/format_rewards": 0.4, "train/format_rewards_original": 0.3, "train/accuracy_rewards_original": 0.2}]
    (tmp_path / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    series = read_series(str(tmp_path))
    assert series["train/reward"] == [(1, 0.5), (2, 0.6), (3, 0.7)]
    assert series["train/format_rewards_original"] == [(1, 0.2), (3, 0.3)]
    assert dict(PANELS)["format reward"] == ["train/format_rewards", "train/format_rewards_original"]
    out = plot([str(tmp_path)], str(tmp_path / "curves.png"))
    assert (tmp_path / "curves.png").stat().st_size > 10_000 and out.endswith("curves.png")
