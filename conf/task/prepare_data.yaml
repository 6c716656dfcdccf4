# @package task
# The downloaded SynLoc release: extract its zip archives into `out` (idempotent: what is there is kept, a
# differing file is an error), verify every split's annotation file and frames and the frames' pixel scale,
# and print the command line that runs on it.
name: prepare_data
fn: synloc_exp.tasks.prepare_data.run
archives: ${paths.data_dir}/SoccerNet/SpiideoSynLoc  # where the SoccerNet downloader writes them
out: ${paths.data_dir}/SpiideoSynLoc
splits: [train, val, test, challenge]  # required; `mini` is verified too when annotations/mini.json is there
check: size  # an existing file counts as extracted with the member's size; crc: also its CRC-32 (reads it)
sample_frames: 16  # frame headers read per split against the declared width/height
command: python -m synloc_exp +sweeps=ablations scale=paper  # printed before `data=synloc data.root=<out>`
# Download first with the SoccerNet package (pip install -e '.[synloc]'); credentials from the environment
# variables SPIIDEO_RESEARCH_USER and SPIIDEO_RESEARCH_PASSWORD, never stored.
download: false
version: null  # null: the 4K frames; fullhd: the 1920x1080 ones (annotations.zip is the 4K one either way)
