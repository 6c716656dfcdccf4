# @package task
# Download the published starting weights (OpenMMLab's, Apache-2.0) that the config's `detector` and `pose`
# init_checkpoint name, to those paths; or the registered ones in `names`, into `out_dir`. A file already
# there is kept when its SHA-256 matches and refused otherwise. The only task that downloads anything.
name: fetch_weights
fn: synloc_exp.tasks.fetch_weights.run
names: null              # e.g. [rtmdet_m_coco, rtmpose_x_body7_halpe26_384x288]; null: what the config names
out_dir: ${paths.weights_dir}
base_url: null           # a mirror (or a file:// folder) holding the files by name; null: the published URLs
urls: {}                 # per-name URL, over base_url
progress: true
