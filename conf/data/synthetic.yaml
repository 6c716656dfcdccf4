# The embedded default: a procedural benchmark in the exact SynLoc format, generated on first use into
# <root>/<width>x<height>-<hash of the generation settings> and reused afterwards (see
# synloc_exp.data.synthetic.ensure_dataset). Every key but name, root, splits and workers is part of the hash.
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
people: [10, 30]  # per frame, all roles (players, goalkeepers, referees, bystanders)
bystanders: [0, 4]
cluster_prob: 0.45  # chance of a tight cluster of 3-6 players in a frame
supersample: 2  # people are drawn at 2x and area-downsampled (anti-aliasing); 1 at 4K
jpeg_quality: 90
noise: [1.0, 3.5]  # sensor noise sigma range (grey levels)
min_visible_area: 1.0  # output pixels a person must show to be annotated
workers: 2  # processes; does not change the files
