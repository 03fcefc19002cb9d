"""random (and the expert) on EB-ALFRED's 300 under embodiedbench, with one of issue 47's rule changes undone per variant.
Usage: PYTHONPATH=. python docs/results/eb_rules_20261225/random_ablation.py new|episode_counter|no_retry|no_slices|knife|expert  (old: run it from a
checkout of the commit before, 44fbc20^, with variant old or expert_old). Reads ../shared/data."""
import json, os, sys
variant = sys.argv[1]
from embrl.config import load_config
from embrl.evaluation.runner import evaluate
SH = "../shared/data"
import embrl.envs.alfred_world as W
if variant == "no_retry":
    orig = W.SymbolicWorld._do_put_eb
    def put_one(self):
        of = self.scene.of_type
        ft = self.ent(self.focus).type if self.focus else None
        self.scene.of_type = lambda t: [e for e in of(t) if e.name == self.focus] if t == ft else of(t)
        try:
            return orig(self)
        finally:
            del self.scene.of_type
    W.SymbolicWorld._do_put_eb = put_one
if variant == "no_slices":
    init = W.SymbolicWorld.__init__
    def i2(self, *a, **k):
        init(self, *a, **k); self.cut_pieces = False
    W.SymbolicWorld.__init__ = i2
if variant == "knife":
    sl = W.SymbolicWorld._do_slice_eb
    def s2(self, token):
        if self.holding is None or self.ent(self.holding).type not in W.CUTTERS:
            raise W.InvalidAction("Slice action failed")
        return sl(self, token)
    W.SymbolicWorld._do_slice_eb = s2
over = [f"eval.src={SH}/alfred/alfred_valid_seen.jsonl", f"eval.splits={SH}/embodiedbench/eb_alfred_splits.json",
        f"eval.policy={'expert' if variant.startswith('expert') else 'random'}", f"eval.out=runs/abl/{variant}"]
if variant == "episode_counter":
    over.append("eval.put_count_scope=episode")
res = evaluate(load_config(None, over))
s = res["summary"]
print(json.dumps({"variant": variant, **{k: [round(v["success_rate"], 4), round(v["progress_rate"], 4)] for k, v in s.items()}}))
