"""The ``hydraulic-ftc bag ...`` commands, one module each, registered by :data:`BAG_COMMANDS`.

Each module has ``register(subparsers)``, which adds its parser with
``set_defaults(func=...)``; ``func(args, console) -> int`` is the exit code.
User errors raise a HydraulicFtcError subclass: the CLI prints ``ERROR: ...``
and exits non-zero with no traceback.
"""

BAG_COMMANDS: tuple[str, ...] = ("bag_info", "bag_plot", "bag_export", "bag_evaluate", "bag_replay", "bag_recover")
