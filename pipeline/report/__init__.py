"""What eval writes for people: run metrics, plots and the report."""
