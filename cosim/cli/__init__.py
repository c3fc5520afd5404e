"""The ``cosim`` command."""
