"""User-facing errors: the CLI turns these into one line on stderr and exit code 2."""

import sys
from pathlib import Path


class UserError(ValueError):
    """A mistake the user can fix (bad flag, bad value, bad file); never a bug in hodt."""


def run_script(main) -> int:
    """Run a script's ``main()`` as the CLI runs a command: a ``UserError`` is one line on stderr
    and exit code 2 (``sys.exit(run_script(main))`` in a research script)."""
    try:
        code = main()
    except UserError as error:
        print(f"{Path(sys.argv[0]).name}: error: {error}", file=sys.stderr)
        return 2
    return code if isinstance(code, int) else 0
