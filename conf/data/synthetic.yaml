# The embedded default: a procedural benchmark in the exact SynLoc format, generated on first use.
name: synthetic
root: ${paths.data_dir}/synthetic
splits: [train, val, test, challenge]
