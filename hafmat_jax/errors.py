"""The one exception type for bad user input.

Anything a user can get wrong (a missing or corrupt file, a wrong shape, an unknown preset)
raises `InputError` with a one-line message that names the file or argument and what is wrong.
The command line turns it into `error: <message>` and exit code 2; everything else is an
internal fault (exit code 1).
"""


class InputError(ValueError):
    """Bad input from the user: the message names the file or argument and the problem."""
