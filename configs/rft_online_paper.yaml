# Online multi-turn RFT at the paper's scale (README "Online multi-turn RFT"): rft_paper.yaml's model, placement,
# learner and GRPO settings, with whole EB-ALFRED episodes in the loop instead of the offline per-step reward.
# 8 vLLM engines play groups of 8 episodes of one task, handed out by 16 environment workers (CPU actors).
base: rft_paper.yaml
data:
  # a turn's context: the EB-ALFRED prompt plus up to the protocol's limits of earlier turns and feedback
  prompt_max_len: 16384
  overlong: truncate
rollout:
  generate_max_len: 2048  # per planner turn (EmbodiedBench's budget for local models)
  max_model_len: 18432
reward:
  mode: online
  progress_weight: 0.0  # the outcome alone (Embodied-Planner-R1's choice); raise for a denser signal
  turn_format_weight: 0.0
online:
  num_env_workers: 16
  env_num_cpus: 1.0
  protocol: embodiedbench
  max_env_steps: 30
  max_invalid_actions: 10
rft:
  rollout_batch_size: 16  # tasks per generation round: 16 groups x 8 episodes = the 128-trajectory training round
logging:
  output_dir: runs/rft_online_paper
