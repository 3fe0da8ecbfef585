"""The ``soul-ao`` verbs, one module each with ``HELP``, ``add_arguments(parser)`` and ``main(args) -> int``."""
