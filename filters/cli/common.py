"""What every command module shares: exit codes and the usage error (spec/cli.md)."""

EXIT_OK, EXIT_FAILURE, EXIT_INPUT = 0, 1, 2


class UsageError(Exception):
    """Bad command-line usage (exit 2)."""
