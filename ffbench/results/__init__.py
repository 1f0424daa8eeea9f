"""What a run leaves: the trace, its metrics, the checks against [expect]."""
