"""Prefect tasks: thin cached wrappers around the clusterte library (artifact I/O, caching)."""
