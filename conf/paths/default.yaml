# Every path of a run. `root` is the project root found from the installed package (or SYNLOC_EXP_ROOT),
# never the working directory, so runs resolve the same from anywhere.
root: ${synloc_root:}
data_dir: ${.root}/data
cache_dir: ${.root}/cache
# Published starting weights (task=fetch_weights downloads them here; nothing is downloaded implicitly).
weights_dir: ${.root}/weights
outputs_dir: ${.root}/outputs
output_dir: ${hydra:runtime.output_dir}
tracking_uri: ${synloc_tracking_uri:${.root}}
