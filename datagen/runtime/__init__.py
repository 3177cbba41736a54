"""Run-time machinery: seeds, progress bars, the output lock, the executor of work units."""
