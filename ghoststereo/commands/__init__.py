"""The ``ghoststereo`` commands whose flags live outside their capability's module.

Each command module (here, and ``ghoststereo.evaluate``, ``ghoststereo.train.cli``,
``ghoststereo.adapt_cli``) exposes ``add_arguments(parser)`` and ``run(args) -> int``;
``ghoststereo.cli`` registers them. Adding the flags must not import torch: usage errors are
reported before it loads.
"""
