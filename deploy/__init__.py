"""Launching zenav: the ``zenav`` command line, the local launcher, configuration files
and multi-machine templates."""
