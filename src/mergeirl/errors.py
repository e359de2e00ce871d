"""The one exception type that the command line turns into a one-line message and exit code 2."""


class InputError(Exception):
    """Bad input from the user: a file, an argument or a run folder that cannot be used.

    The message must be one line that names the file (and line or column, where
    there is one) and says what is wrong.
    """
