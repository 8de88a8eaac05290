"""One module per ``fp3`` subcommand, each with a ``Config`` dataclass and ``main(config) -> int``."""
