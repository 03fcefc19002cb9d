"""Experimental options: each measured on a small run or on mock engines only, or changing what the paper's method
trains. Their keys are the config's `experimental:` section (all off by default, the paper's behaviour); the code
below the core calls in here only when one is on. An option leaves this area when a measured win at the paper's
scale earns it a place in the core, or is deleted.

- partial_groups.py, prompt_history.py: experimental.partial_group / partial_rule / partial_min_pass / history_decay
- actors/experimental/stream.py: experimental.stream (no round barrier)
"""
