# @package _global_
# The CPU demo: the whole ablation in under 45 minutes on two cores.
scale_name: demo
