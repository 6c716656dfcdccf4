# The released SpiideoSynLoc layout: <root>/{train,val,test,challenge}/NNNNNN.jpg and
# <root>/annotations/<split>.json (download with the SoccerNet package, see the README).
name: synloc
root: ${paths.data_dir}/SpiideoSynLoc
variant: 4k
splits: [train, val, test, challenge]
# Frames may live elsewhere than the annotations (e.g. full-HD frames beside the 4K annotation files).
images_root: null
# Pixel scale of the frames relative to the annotation files; `auto` reads it from the frame headers (every frame must have the same scale).
scale: auto
