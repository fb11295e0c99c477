# Embedded MLflow store: sqlite in the project root, artifacts in ./mlruns (`make ui` opens it).
enabled: true
uri: sqlite:///${project_root:}/mlflow.db
experiment: opi-runner
artifact_root: ${project_root:}/mlruns
