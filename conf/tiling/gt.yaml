# The ground-truth boxes with score 1: the upper bound of any detector.
defaults: [full]
strategy: gt
