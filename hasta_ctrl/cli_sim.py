"""``hasta sweep`` and ``hasta reproduce`` (simulation study)."""


def register(subparsers) -> None:
    """Add the simulation subcommands to the ``hasta`` parser."""
