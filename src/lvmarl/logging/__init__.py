"""Run outputs: the metrics table, the summary, the progress bar."""
