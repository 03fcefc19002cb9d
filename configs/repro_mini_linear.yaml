# Ablation of `make repro-mini`: the linear accuracy curve n/k instead of the progressive n(n+1)/(k(k+1)).
base: repro_mini.yaml
reward:
  accuracy_curve: linear
repro:
  out_dir: runs/repro_mini_linear
