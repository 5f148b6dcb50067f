"""The ``ecoshift`` command-line front end: one table of subcommands over the product's packages.

It is not ECU code: it dispatches lazily to ``controller`` (the ECU runtime), ``plant_sim``,
``training`` and ``canlog`` (captured-log decoding).
"""
