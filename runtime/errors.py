"""The one base class for errors caused by the user's input (files, flags, frames).

The CLI prints these as a single line naming the problem and the fix, with no traceback; any
other exception is a bug and keeps its traceback. It lives in the runtime because the runtime is
the dependency leaf every other stage may import.
"""


class PoselectrError(Exception):
    """Bad input: the message says what was wrong and what to do."""
