# Ablation of `make repro-mini`: no online accuracy filter (every group trains).
base: repro_mini.yaml
filter:
  enabled: false
repro:
  out_dir: runs/repro_mini_no_filter
