"""One contract for every `python -m asymloc_jax.<tool>`: bad input is one line on stderr
and exit code 2; an unexpected internal error keeps its traceback (exit 1).

Bad input is what the checks raise: `BadInput` (or its subclasses), `ValueError`,
`FileNotFoundError` / `IsADirectoryError` / `PermissionError` and `KeyError` from config
lookups. `--debug` anywhere on the command line re-raises with the full traceback.
"""

from __future__ import annotations

import sys


class BadInput(ValueError):
    """A user-supplied file, key or value is wrong; the message names it."""


BAD_INPUT = (BadInput, ValueError, FileNotFoundError, IsADirectoryError, PermissionError,
             KeyError)


def message(e):
    """The one line shown for exception e (KeyError's repr quotes are dropped)."""
    text = e.args[0] if isinstance(e, KeyError) and e.args else str(e)
    text = " ".join(str(text).split())
    return f"{type(e).__name__}: {text}" if not isinstance(e, BadInput) else text


def run(main, argv=None, prog="asymloc_jax"):
    """Calls main(argv) and maps bad input to (one line, exit 2). Returns the exit code."""
    argv = list(sys.argv[1:] if argv is None else argv)
    debug = "--debug" in argv
    argv = [a for a in argv if a != "--debug"]
    try:
        rc = main(argv)
    except BAD_INPUT as e:
        if debug:
            raise
        print(f"{prog}: error: {message(e)}", file=sys.stderr)
        return 2
    return 0 if rc is None else rc
