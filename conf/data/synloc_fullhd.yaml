# The full-HD (1920x1080) variant of the release: same cameras, pixels scaled by 1/2.
defaults: [synloc]
name: synloc_fullhd
root: ${paths.data_dir}/SpiideoSynLoc_fullhd
variant: fullhd
