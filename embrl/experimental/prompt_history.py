"""Per-prompt history of the filter's per-sample values (experimental.partial_rule=history): what a prompt's earlier
groups scored predicts whether its next group can pass, so a group whose first samples repeat a dropped pattern
need not be drawn to the end."""

from __future__ import annotations

from typing import Any, Dict, List, Sequence

from embrl.experimental.partial_groups import VALUE_GRID
from embrl.filter import sample_values


class PromptHistory:
    def __init__(self, decay: float, metric: str = "full_match_fraction"):
        if not 0.0 <= decay <= 1.0:
            raise ValueError(f"prompt history decay must be within [0, 1] (got {decay})")
        self.decay, self.metric = decay, metric
        self._values: Dict[str, Dict[float, float]] = {}  # uid -> metric value -> weight
        self.samples, self.kept = 0, 0  # every decided group's samples (early-stopped ones too), and the groups kept

    def min_pass(self, n: int, k: int) -> float:
        """experimental.partial_min_pass=null: finishing a group costs n - k samples; stopping one that would have passed
        costs a kept group, about (samples per kept group) to replace. Finish when P x that >= n - k. The estimate
        starts from one kept group per 2n samples, so the first round neither stops everything nor nothing."""
        per_kept = (self.samples + 2 * n) / (self.kept + 1)
        return min(1.0, (n - k) / per_kept)

    def record(self, uid: str, accuracies: Sequence[float], kept: bool = False) -> None:
        """A decided group of `uid`: its samples weigh 1 each, what came before `decay` times what it weighed."""
        self.samples += len(accuracies)
        self.kept += int(kept)
        # the policy moves between a prompt's visits: older groups count for less
        old = {v: w * self.decay for v, w in self._values.get(uid, {}).items() if w * self.decay > 1e-6}
        for v in sample_values(accuracies, self.metric):
            v = round(v * VALUE_GRID) / VALUE_GRID
            old[v] = old.get(v, 0.0) + 1.0
        self._values[uid] = old

    def get(self, uid: str) -> Dict[float, float]:
        return dict(self._values.get(uid, {}))

    def state_dict(self) -> Dict[str, Any]:
        # JSON keys are strings: the values travel as [value, weight] pairs
        return {"metric": self.metric, "samples": self.samples, "kept": self.kept,
                "values": {u: sorted(h.items()) for u, h in self._values.items()}}

    def load_state_dict(self, state: Dict[str, Any]) -> None:
        if state.get("metric", self.metric) != self.metric:
            raise ValueError(f"the checkpoint's prompt history holds 'filter.metric'={state['metric']} values; this run has "
                             f"'filter.metric'={self.metric}: resume with the same metric, or start a fresh run")
        self._values = {u: {float(v): float(w) for v, w in pairs} for u, pairs in state.get("values", {}).items()}
        self.samples, self.kept = state.get("samples", 0), state.get("kept", 0)

    def for_uids(self, uids: List[str]) -> Dict[str, Dict[float, float]]:
        return {u: self.get(u) for u in uids if u in self._values}
