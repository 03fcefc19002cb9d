"""`embrl sft` on the learner's N ranks (learner.num_nodes x learner.num_gpus_per_node), the Ray learner group RFT
uses: each optimizer step's rows split over the ranks (embrl/sft.py `split_window`), the loss normalized by the
whole step's label tokens, so N ranks train what one rank would on the same rows. The calls are LocalSFT's."""

from __future__ import annotations

from typing import Any, Dict, List, Tuple

import ray

from actors.cluster import init_ray
from actors.learner_group import LearnerGroup
from actors.placement import actor_options, create_groups, plan_sft_layout, wait_ready
from actors.storage import check_paths
from embrl.learner.batching import micro_batches
from embrl.sft import combine_sft


class GroupSFT:
    def __init__(self, cfg: Any, model_path: str, lcfg: Any, total: int, freeze_language: bool):
        self.cfg = cfg
        self._owns_ray = init_ray(cfg)
        try:
            self._start(cfg, model_path, lcfg, total, freeze_language)
        except BaseException:
            if self._owns_ray:
                ray.shutdown()
            raise

    def _start(self, cfg: Any, model_path: str, lcfg: Any, total: int, freeze_language: bool) -> None:
        s = cfg.sft  # rank 0 writes the model and the checkpoints on its node, every rank reads the model and the rows
        check_paths({"model.path": model_path, "sft.dataset": s.dataset, "sft.output_dir": s.output_dir}, ("sft.output_dir",),
                    cfg.resources.placement_timeout_s)
        layout = plan_sft_layout(cfg)
        self._pgs = create_groups(layout, cfg.resources.placement_timeout_s)
        self.group = LearnerGroup(lcfg, model_path, total, actor_options(layout, self._pgs, "actor"),
                                  learner_kwargs={"freeze_language": freeze_language})
        wait_ready({f"learner rank {i}": r for i, r in enumerate(self.group.ready_refs())}, cfg.rollout.start_timeout_s)
        self.world_size = self.group.world_size

    @property
    def step(self) -> int:
        return self.group.call_all("step_count")[0]

    def sft_round(self, micros: List[List[List[Any]]], total: int, num_micro: int, lent: List[bool]) -> Dict[str, float]:
        refs = [rank.sft_round.remote(m, total, num_micro, w) for rank, m, w in zip(self.group.ranks, micros, lent)]
        return combine_sft(self.group._get(refs), total)

    def eval_loss(self, examples: List[Any], micro_batch_size: int) -> float:
        shards = self.group.shard(examples)  # round-robin; a rank without any is lent one and counts nothing
        lent = [r >= len(examples) for r in range(self.world_size)]
        n_mb = max(len(list(micro_batches(idx, micro_batch_size))) for idx in shards)
        refs = [rank.sft_eval_sums.remote([examples[i] for i in idx], micro_batch_size, n_mb, w)
                for rank, idx, w in zip(self.group.ranks, shards, lent)]
        sums: List[Tuple[float, int]] = self.group._get(refs)
        return sum(s for s, _ in sums) / max(sum(n for _, n in sums), 1)

    def save_model(self, out_dir: str, model_path: str) -> None:
        self.group.call_all("save_model", out_dir, model_path)

    def save_checkpoint(self, out_dir: str, model_path: str) -> None:
        self.group.call_all("save", out_dir, model_path)  # the model (rank 0) and every rank's state

    def load_state(self, ckpt_dir: str) -> None:
        self.group.call_all("load_state", ckpt_dir)

    def parameter_counts(self) -> Tuple[int, int]:
        return self.group.call_all("parameter_counts")[0]

    def close(self) -> None:
        from ray.util.placement_group import remove_placement_group

        for r in getattr(self.group, "ranks", []):
            ray.kill(r)
        for pg in self._pgs.values():
            remove_placement_group(pg)
        if self._owns_ray:
            ray.shutdown()


def group_trainer(cfg: Any):
    """run_sft's make_trainer for the ranks of `cfg`."""
    return lambda model_path, lcfg, total, freeze_language: GroupSFT(cfg, model_path, lcfg, total, freeze_language)
