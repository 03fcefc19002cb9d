"""Prompts for the engines: episodes over the dataset in a seeded order, `rollout_batch_size` at a time, with a
position that checkpoints save and resumes restore."""

from __future__ import annotations

import random
from typing import Any, Dict, List

from embrl.errors import InputError
from embrl.samples import PromptRequest, request_seed

ROW_FIELDS = ("id", "message", "label")


class PromptFeeder:
    def __init__(self, rows: List[Dict[str, Any]], batch_size: int, episodes: int, n_samples: int, seed: int, rollout_seed: int, shuffle: bool = True):
        if not rows:
            raise InputError("the RFT dataset is empty (rebuild it with `embrl data alfred`)")
        for i, row in enumerate(rows):  # a dataset built elsewhere: named here, not as a KeyError mid-run
            missing = [k for k in ROW_FIELDS if not isinstance(row, dict) or k not in row]
            if missing:
                raise InputError(f"RFT dataset row {i} has no field {', '.join(repr(k) for k in missing)} "
                                 "(rebuild it with `embrl data alfred`)")
        self.rows, self.batch_size, self.episodes = rows, batch_size, episodes
        self.n, self.seed, self.rollout_seed, self.shuffle = n_samples, seed, rollout_seed, shuffle
        self.episode, self.pos = 0, 0
        self._order = self._make_order(0)

    def _make_order(self, episode: int) -> List[int]:
        order = list(range(len(self.rows)))
        if self.shuffle:
            random.Random(self.seed * 1000 + episode).shuffle(order)
        return order

    @property
    def exhausted(self) -> bool:
        return self.episode >= self.episodes

    def next_batch(self, version: int) -> List[PromptRequest]:
        out: List[PromptRequest] = []
        while len(out) < self.batch_size and not self.exhausted:
            if self.pos >= len(self._order):
                self.episode += 1
                self.pos = 0
                if self.exhausted:
                    break
                self._order = self._make_order(self.episode)
            row = self.rows[self._order[self.pos]]
            key = (self.episode, self.pos)
            out.append(PromptRequest(key, row["id"], row["message"], list(row["label"]), self.n, request_seed(self.rollout_seed, row["id"], self.episode, version)))
            self.pos += 1
        return out

    def state_dict(self) -> Dict[str, Any]:
        return {"episode": self.episode, "pos": self.pos}

    def load_state_dict(self, state: Dict[str, Any]) -> None:
        self.episode, self.pos = state["episode"], state["pos"]
        self._order = self._make_order(self.episode)

    def steps_per_episode_estimate(self, train_batch_size: int) -> int:
        return max(1, len(self.rows) * self.n // train_batch_size)
