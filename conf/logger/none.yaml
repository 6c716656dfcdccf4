enabled: false
tracking_uri: ${paths.tracking_uri}
experiment_name: synloc-exp
run_name: null
