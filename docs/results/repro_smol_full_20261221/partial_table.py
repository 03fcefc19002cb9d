"""The table of a `make repro-smol` run that has not finished (results.json is written at the end), from the
evaluation summaries its stages leave: mean ± spread over the seeds evaluated so far, with their count.
Usage (from the repository root, which holds `launch`): PYTHONPATH=. python docs/results/repro_smol_full_20261221/partial_table.py runs/repro_smol"""
import glob
import json
import os
import sys

from launch.repro import aggregate

ORDER = ("base", "sft", "sft_sft", "sft_rft")


def summaries(root):
    res = {}
    for p in sorted(glob.glob(os.path.join(root, "seed*", "eval", "*", "summary.json"))):
        model = p.split(os.sep)[-2]
        seed = int(p.split(os.sep)[-4][len("seed"):])
        with open(p) as f:
            res.setdefault(model, {})[seed] = json.load(f)["summary"]
    return res


def main(root):
    res = summaries(root)
    table = aggregate(res)
    print("| model | seeds | success | progress | env steps | invalid-action ratio | format reward | per seed (success) |")
    print("|---|---|---|---|---|---|---|---|")
    for m in sorted(table, key=lambda m: ORDER.index(m) if m in ORDER else len(ORDER)):
        r = table[m]["all"]
        per = ", ".join(f"{res[m][s]['all']['success_rate']:.3f}" for s in sorted(res[m]))
        print(f"| {m} | {len(res[m])} | {r['success_rate']:.3f} ± {r['success_rate_std']:.3f} | "
              f"{r['progress_rate']:.3f} ± {r['progress_rate_std']:.3f} | {r['env_steps']:.1f} | "
              f"{r['invalid_action_ratio']:.3f} | {r['format_reward_mean']:.3f} | {per} |")


if __name__ == "__main__":
    main(sys.argv[1])
