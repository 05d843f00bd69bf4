"""User-facing errors: the CLI turns these into one line on stderr and exit code 2."""


class UserError(ValueError):
    """A mistake the user can fix (bad flag, bad value, bad file); never a bug in hodt."""
