# Embedded MLflow store: sqlite in the project root (`make ui` opens it), artifacts in mlruns/
# beside the store wherever tracking.uri points (a server URI: the server's own artifact store).
enabled: true
uri: sqlite:///${project_root:}/mlflow.db
experiment: opi-runner
artifact_root: ${artifacts_beside:${.uri}}
