"""The package's own error type: bad user input, reported in one line by the CLI (exit status 2)."""


class InputError(ValueError):
    """Bad user input (cycle, vehicle file, option value). The message names the problem."""
