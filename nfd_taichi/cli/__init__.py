"""Command-line entry points (``scripts/*.py`` and the ``nfd-*`` commands): parse, build the
configs, call the library, print. Bad input ends with one line on stderr and status 2."""
