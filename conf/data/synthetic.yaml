# The embedded default: a procedural benchmark in the exact SynLoc format, generated on first use into
# <root>/<width>x<height>-<hash of the generation settings> and reused afterwards (see
# synloc_exp.data.synthetic.ensure_dataset). Every key but name, root, splits and workers is part of the hash
# (`release` only where it differs from its defaults).
# Demo size: 960x540 frames (a 4x downsample of the release's 4K), so far-touchline athletes are ~8-15 px
# tall and a 3x-downsampled full-frame pass (detector input 320) loses many of them.
name: synthetic
root: ${paths.data_dir}/synthetic
splits: [train, val, test, challenge]
width: 960
height: 540
num_images:
  train: 300
  val: 60
  test: 60
  challenge: 30
seed: 0
num_arenas: 17
# Held-out arenas, as in SynLoc: the splits' arena sets are disjoint.
arena_splits:
  train: [0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10]
  val: [11, 12]
  test: [13, 14]
  challenge: [15, 16]
# People per frame, all roles (players, goalkeepers, referees, bystanders): mean 15 with frames under 10, as
# the paper's A1 AR@1 of 0.062 bounds the real test split's mean at about 16.
people: [6, 24]
bystanders: [0, 3]  # behind the far touchline and the goal line
near_side: [0, 2]  # substitutes and staff in the technical area, by the near touchline ...
near_side_prob: 0.5  # ... in this share of the frames
near_third: 0.07  # share of the players in the third of the pitch nearest the camera
cluster_prob: 0.45  # chance of a tight cluster of 3-6 players in a frame
supersample: 2  # people are drawn at 2x and area-downsampled (anti-aliasing); 1 at 4K
jpeg_quality: 90
noise: [1.0, 3.5]  # sensor noise sigma range (grey levels)
min_visible_area: 1.0  # output pixels a person must show to be annotated
workers: 2  # processes; does not change the files
# The release's published form (all defaults: the project's own layout, and not part of the hash).
# task=generate_data prints the `data=synloc data.root=<root>` that reads the root as released data.
release:
  layout: false  # true: annotations/challenge_public.json without ground truth, organizers/challenge_private.json
  frames: full  # half: frames at half size beside the unscaled annotation files (the full-HD download)
  zips: false  # true: also <root>-zips/<split>.zip and annotations.zip, as the SoccerNet downloader delivers them
  mini: 0  # frames of the `mini` split (annotations/mini.json, mini/): the first frames of train; 0: none
