"""The sampled loop and the run: prepare, run, user code."""
