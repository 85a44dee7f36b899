"""Reporting: summaries of result directories, tables, figures, the paper's claims and the
Markdown report (computed from results, never hand-written). Imports no runner."""
