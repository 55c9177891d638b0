"""What a run leaves on record: the run folder's layout, ``status.json``, provenance, resume, MLflow.

``layout`` (where each stage's files live in a run folder), ``files`` (atomic writes, output
errors), ``status`` (``status.json``: running, ok, failed, interrupted), ``provenance`` (git
commit, versions, host), ``resume`` (which stages of an earlier run can be reused),
``logfile`` (``run.log``), ``mlflow_store`` (every run and sweep job as an MLflow run).
"""
