# MLflow: SQLite store under outputs/ unless tracking.uri or MLFLOW_TRACKING_URI says otherwise.
enabled: true
uri: null
experiment: obsguide
sweep_name: null
