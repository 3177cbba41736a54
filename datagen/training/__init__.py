"""Training tools: the trainer, evaluation, the SIFT baseline, the demo run, the reference's recipes."""
