"""Prefect flows: composition only. Each flow owns its MLflow run.

Importing ``flows`` puts the numeric mode in place before numpy loads (``clusterte.numerics``):
every entry point (the command line, a Prefect worker running a deployment) comes through here.
"""

from clusterte import numerics

numerics.apply()
