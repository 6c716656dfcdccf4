# The released SpiideoSynLoc layout: <root>/{train,val,test,challenge}/NNNNNN.jpg and
# <root>/annotations/<split>.json (download with the SoccerNet package, see the README).
name: synloc
root: ${paths.data_dir}/SpiideoSynLoc
variant: 4k
splits: [train, val, test, challenge]
