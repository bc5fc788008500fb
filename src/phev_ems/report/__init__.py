"""The paper's experiment end to end: runs, tables, figures and the report."""
