"""The command line: one module per subcommand, ``main`` in :mod:`wocfd.cli.main`.

Only this package may import the simulator (``wocfd.sim``), the drivers (``wocfd.drivers``) or a
vendor library; the core reaches devices through plugin entry points
(``tests/test_architecture.py`` keeps it so).
"""
