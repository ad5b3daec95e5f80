"""One module per ``deformjax`` command; see :mod:`deformjax.cli`. Each stays thin: it parses
arguments and calls the library."""
