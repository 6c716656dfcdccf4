# MLflow tracking. The URI defaults to sqlite:///<project root>/mlflow.db; MLFLOW_TRACKING_URI wins.
enabled: true
tracking_uri: ${paths.tracking_uri}
experiment_name: synloc-exp
run_name: null
