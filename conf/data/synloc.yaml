# The released SpiideoSynLoc layout: <root>/{train,val,test,challenge}/NNNNNN.jpg and
# <root>/annotations/<split>.json, the challenge's without ground truth as challenge_public.json (download and
# extract with task=prepare_data, see the README).
name: synloc
root: ${paths.data_dir}/SpiideoSynLoc
variant: 4k
splits: [train, val, test, challenge]
# Split -> annotation file name under annotations/ (absent: <split>.json). The release's `mini` split is
# annotations/mini.json and needs no entry.
annotation_files:
  challenge: challenge_public.json
# Frames may live elsewhere than the annotations (e.g. full-HD frames beside the 4K annotation files).
images_root: null
# Pixel scale of the frames relative to the annotation files; `auto` reads it from the frame headers (every
# frame must have the same scale). Every pixel setting of the config (grid.slice_size, tiling.delta) is in the
# annotation files' pixels and follows this scale to the frames.
scale: auto
