"""The `refscan` command lines (only this package imports the GUI)."""
