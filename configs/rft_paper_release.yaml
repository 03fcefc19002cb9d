# The paper's public release (its OpenRLHF fork and launch script) where it differs from the text:
# format weights 0.125/0.125/0.25, no code-fence unwrapping, a 0.25 single-step over-plan penalty,
# the mean-accuracy filter, and every model colocated on the same 8 GPUs with Adam offloaded. Colocated, the weights
# go by CUDA IPC (NCCL refuses two ranks on one GPU); sleep mode frees the engines' memory while the learner trains.
base: rft_paper.yaml
rollout:
  gpu_memory_utilization: 0.3
  sync_backend: ipc
learner:
  adam_offload: true
resources:
  colocate_all: true
reward:
  format_weights: [0.125, 0.125, 0.25]
  strip_code_fence: false
  single_step_penalty: 0.25
filter:
  metric: mean_accuracy
logging:
  output_dir: runs/rft_paper_release
