"""Prefect flows: composition only. Each flow owns its MLflow run."""
