# Boundary-Aware Adaptive Tiling: coarse pass, SAHI grid, windows grown until no coarse box is cut.
defaults: [full]
strategy: baat
