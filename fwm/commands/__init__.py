"""Command groups of the ``fwm`` CLI, one module each (see :mod:`fwm.cli`)."""
