"""Subcommands of the ``capillary`` CLI (one module each, ``register(subparsers)``)."""
