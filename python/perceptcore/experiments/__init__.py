"""The experiments behind the CLI: training, evaluation tables, prediction videos."""
