# MLflow: SQLite store under outputs/ unless tracking.uri or MLFLOW_TRACKING_URI says otherwise.
enabled: true
uri: null
experiment: obsguide
sweep_name: null
log_meshes: false   # log each branch's result shapes to the run: meshes/<node>/<object>.ply (decoded: canonical frame, z up; a capture's: its own)
