# Multi-node DDP (e.g. SLURM: one task per GPU; Lightning reads the SLURM environment).
defaults: [ddp]
devices: 4
num_nodes: 2
