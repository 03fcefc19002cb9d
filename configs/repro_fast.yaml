# The fast variant of `make repro-mini` (about 3 minutes on 2 cores; tests/e2e/test_repro_fast.py runs it):
# the same stages at a size where the RFT stage still has something to learn. A 2-layer, 128-wide model learns
# the plan's JSON skeleton from the prompts' tails (the warm-up), then SFT on the full prompts; its samples parse
# often enough (about 1 in 4 at temperature 0.7, 1 in 13 at 1.0) that GRPO groups have reward spread, and 20 steps on
# 8 prompts raise the training reward (format, mostly) from 0.12-0.20 to 0.24-0.45 (seeds 0-2; README).
base: repro_mini.yaml
model:
  tiny:
    hidden_size: 128
    num_hidden_layers: 2
    num_attention_heads: 2
    num_key_value_heads: 1
    intermediate_size: 256
data:
  max_samples: 8  # RFT prompts: the first extra trajectories' steps, visited 10 times in 20 steps
rollout:
  temperature: 0.7
  generate_max_len: 128
learner:
  learning_rate: 1.0e-4  # 2e-4 (at temperature 1.0) broke the policy within 2 steps: every sample ran to the length limit
rft:
  rollout_batch_size: 4
  train_batch_size: 16
  num_episodes: 40
  max_steps: 20
filter:
  enabled: false  # accuracy is ~0 at this size: the accuracy filter would keep no group (see repro_mini.yaml for it)
sft:
  num_train_epochs: 2
  learning_rate: 1.0e-3
  per_device_batch_size: 4
eval:
  max_new_tokens: 24
repro:
  out_dir: runs/repro_fast
  seeds: [0]
  sft_trajectories: 60
  extra_trajectories: 6
  rft_action_space: eb_alfred
  warmup_epochs: 40
  warmup_learning_rate: 2.0e-3
  eval_episodes_per_subset: 2
