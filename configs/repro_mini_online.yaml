# `make repro-online`: `make repro-mini` plus SFT->RFT online (README "Online multi-turn RFT"): from the same SFT model,
# on the same 6 extra trajectories, GRPO with the environment in the loop (reward.mode=online: whole EB-ALFRED episodes,
# the task's outcome as reward), stopped when it has generated as many tokens as that seed's offline SFT->RFT
# (rft.max_generated_tokens), evaluated like every other model. The question it answers: does the real outcome beat
# the paper's offline prefix reward at equal generation cost?
base: repro_mini.yaml
online:
  num_env_workers: 2
  max_env_steps: 30
  max_invalid_actions: 10
repro:
  out_dir: runs/repro_mini_online
  models: [base, sft, sft_sft, sft_rft, sft_rft_online]
  online_overrides:
    # success alone is 0 for nearly every episode of these SFT models, so every group would tie: progress and the
    # per-turn format reward give the groups spread, on the offline reward's scale (accuracy 0-1, format 0-0.5)
    - reward.progress_weight=1.0
    - reward.turn_format_weight=1.0
    # the offline stage's filter keeps groups with some accuracy; its online analogue (some success) keeps none here.
    # Every group trains; a group whose rewards tie gets zero advantages
    - filter.enabled=false
    # a trajectory is the ~3,100-token prompt plus every turn and its feedback (the models' context is 8,192): an
    # episode that outgrows it ends before the turn that would not fit
    - data.prompt_max_len=6144
    - data.overlong=truncate
