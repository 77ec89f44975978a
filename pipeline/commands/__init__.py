"""One module per `udav` subcommand.

Each module defines ``register(subparsers)`` which adds its parser and sets
``func=callable(args) -> int``. The CLI discovers modules here, so a new command is a
new file; ``ORDER`` fixes the order in ``udav --help``.
"""

ORDER = ("demo", "run", "sample", "ingest", "register", "tracks", "segment", "costmap", "plan",
         "finetune", "score", "tables", "figures", "bench")
