"""The ``topocli`` command line: one module per command."""
