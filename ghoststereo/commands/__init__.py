"""The ``ghoststereo`` commands whose flags live outside their capability's module.

Each command module (here, and ``ghoststereo.evaluate``, ``ghoststereo.train.cli``,
``ghoststereo.adapt_cli``) exposes ``add_arguments(parser)`` and ``run(args) -> int``;
``ghoststereo.cli`` registers them. Only ``train``'s flags import torch (they come from
``TrainConfig``): the others' usage errors are reported before it loads.
"""
