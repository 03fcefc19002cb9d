"""Each stage of a `make repro-smol` run directory with its wall time, from the files the stages leave (SFT and RFT
metrics, evaluation summaries), so that a run resumed over several sessions (`repro.reuse=true`) still adds up.
Usage: python docs/results/repro_smol_full_20261221/stage_times.py runs/repro_smol [runs/repro_smol_no_filter ...]"""
import glob
import json
import os
import sys


def rows(path):
    with open(path) as f:
        return [json.loads(line) for line in f if line.strip()]


def stages(root):
    for sd in sorted(glob.glob(os.path.join(root, "seed*"))):
        seed = os.path.basename(sd)
        for name in ("sft", "sft_sft"):
            m = os.path.join(sd, name, "metrics.jsonl")
            if os.path.isfile(m):
                h = rows(m)
                done = os.path.isfile(os.path.join(sd, name, "model", "config.json"))
                yield (f"{seed} {name}", f"{len(h)} steps{'' if done else ', not finished'}",
                       sum(r["sft/seconds"] for r in h if "sft/seconds" in r))
        m = os.path.join(sd, "rft", "metrics.jsonl")
        if os.path.isfile(m):
            h = rows(m)
            kept = sum(r.get("filter/groups_kept", 0) for r in h)
            scored = sum(r.get("filter/groups_scored", 0) for r in h)
            yield (f"{seed} rft", f"{len(h)} steps, {kept} of {scored} groups kept", sum(r.get("time/step", 0) for r in h))
        for s in sorted(glob.glob(os.path.join(sd, "eval*", "*", "summary.json"))):
            model = os.path.basename(os.path.dirname(s))
            with open(s) as f:
                summ = json.load(f)
            # summary.json holds its wall time (engine start included) since 2026-12-21
            yield (f"{seed} {os.path.basename(os.path.dirname(os.path.dirname(s)))} {model}",
                   f"{summ['episodes']} episodes ({summ.get('backend')})" + ("" if "seconds" in summ else ", time not recorded"),
                   summ.get("seconds", 0.0))


if __name__ == "__main__":
    total = 0.0
    for root in sys.argv[1:]:
        for what, detail, sec in stages(root):
            total += sec
            print(f"{os.path.basename(root):<22} {what:<22} {sec / 60:7.1f} min  {detail}")
    print(f"{'total':<45} {total / 60:7.1f} min ({total / 3600:.2f} h)")
