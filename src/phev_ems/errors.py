"""The package's own error type: bad user input, reported in one line by the CLI (exit status 2)."""


class InputError(ValueError):
    """Bad user input (cycle, vehicle file, option value). The message names the problem.

    The message is always one line: line breaks in it (e.g. from a quoted file name or TOML key)
    are written as spaces.
    """

    def __init__(self, message: str = ""):
        super().__init__(" ".join(str(message).splitlines()))
