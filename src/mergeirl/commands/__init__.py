"""Sub-commands of ``mergeirl``: each module has ``HELP``, ``add_arguments`` and ``main``."""
