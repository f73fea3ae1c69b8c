"""One module per ``fimp`` command; see :mod:`fimp.cli`."""
