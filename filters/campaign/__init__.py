"""``spintrack campaign``: many tapes through the stages on Dask, one result table (docs/campaigns.md).

:mod:`.spec` reads and checks the campaign file and makes one task per tape, keyed by a hash of its
inputs; :mod:`.task` runs one task on a worker with the library's functions (the same as the single
commands'); :mod:`.table` makes the rows and writes the Parquet and CSV table; :mod:`.runner` runs the
tasks on a Dask cluster (embedded LocalCluster or a scheduler's address), skips finished ones and
saves each result atomically.
"""
