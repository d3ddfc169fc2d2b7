"""Fleet scale: ``analyze`` and ``replay`` over thousands of logs on a Dask cluster (``dask.distributed``).

``inventory`` (which logs, vehicle and day: manifest CSV or ``VEHICLE/YYYY-MM-DD/`` layout), ``tasks`` (what a
worker does for one log, with the existing single-log functions), ``store`` (atomic per-log results keyed by
content hash and gateway version), ``runner`` (LocalCluster or a running scheduler, progress, resume),
``trends`` (parameters that moved beyond their uncertainty), ``report`` (Parquet tables, ``fleet.md``),
``compare`` (a replay against a baseline, ``summary.md``).
"""
