"""The ``activegeo`` command line: one module per command group."""
