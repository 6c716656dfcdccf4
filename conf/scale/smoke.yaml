# @package _global_
# Seconds-long runs for tests: a handful of tiny frames, tiny models, one epoch.
scale_name: smoke
