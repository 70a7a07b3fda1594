"""The ``sungate`` command: one module per subcommand. The only layer that imports
``firmware_mocks`` and ``cloud``."""
