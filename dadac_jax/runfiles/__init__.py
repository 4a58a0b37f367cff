"""What a run keeps on disk, and how it stops.

* :mod:`~dadac_jax.runfiles.run_dir`: one run per directory, its lock;
* :mod:`~dadac_jax.runfiles.checkpoint`: atomic, checksummed checkpoints and their record;
* :mod:`~dadac_jax.runfiles.run_log`: ``metrics.jsonl``, the CSVs, TensorBoard, the curve;
* :mod:`~dadac_jax.runfiles.progress`: the progress line and throughput;
* :mod:`~dadac_jax.runfiles.stop_signals`: SIGINT / SIGTERM as a request to stop after a chunk.
"""
