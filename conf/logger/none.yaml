enabled: false
tracking_uri: ${paths.tracking_uri}
experiment_name: synloc-exp
run_name: null
# Set by a sweep (its parent run, created before the jobs start); null outside sweeps.
parent_run_id: ${oc.env:SYNLOC_PARENT_RUN_ID,null}
