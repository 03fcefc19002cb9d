# RFT as the paper's text describes it (Table 4, REWARD_SPEC.md defaults): 8 vLLM engines, actor and
# reference each on 8 GPUs with ZeRO-3, GRPO with the full-match accuracy filter [0.1, 0.9].
model:
  path: /models/qwen2.5-vl-7b-sft     # the SFT checkpoint (`embrl sft` output or any HF dir)
  kind: qwen2_5_vl
  build_tiny_if_missing: false
  dtype: bfloat16
  freeze_visual_encoder: true          # freeze_prefix: visual (Table 4) ...
  freeze_projector: true               # ... which also matches visual.merger.* in the fork's Qwen2.5-VL naming
  attn_implementation: flash_attention_2
  image_max_pixels: 262144
  # 7,096 tokens at most a sample: ~6 MB of activations per token over 28 layers (~43 GB) without it; the
  # paper's OpenRLHF/LLaMA-Factory runs checkpoint (the shared-prefix pass is then off)
  gradient_checkpointing: true
data:
  src: data/alfred/alfred_subset_train.jsonl
  dataset_dir: runs/data/rft_paper
  prompt_max_len: 3000
rollout:
  backend: vllm
  num_engines: 8
  tensor_parallel_size: 1
  gpu_memory_utilization: 0.65
  enable_sleep: true
  sync_backend: nccl
  n_samples_per_prompt: 8
  micro_rollout_batch_size: 2
  temperature: 1.0
  generate_max_len: 4096
learner:
  backend: deepspeed
  zero_stage: 3
  num_nodes: 1
  num_gpus_per_node: 8
  bf16: true
  learning_rate: 1.0e-6
reference:  # one actor on one GPU, built only with rft.init_kl_coef > 0 (the paper trains with 0)
  num_nodes: 1
  num_gpus_per_node: 1
resources:
  use_gpu: true
rft:
  rollout_batch_size: 128
  train_batch_size: 128
  micro_train_batch_size: 1
  max_epochs: 1
  num_episodes: 10
  max_steps: 1000
  advantage_estimator: group_norm
  # Table 4 also lists max_samples_len 10000: embrl has no such knob (the key was read by nothing and is gone)
  init_kl_coef: 0.0
reward:
  format_weights: [0.25, 0.125, 0.125]
  strip_code_fence: true
  single_step_penalty: 0.0
  accuracy_curve: progressive
filter:
  enabled: true
  metric: full_match_fraction
  lower: 0.1
  upper: 0.9
logging:
  output_dir: runs/rft_paper
checkpoint:
  save_steps: 50
