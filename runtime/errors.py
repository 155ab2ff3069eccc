"""The one base class for errors caused by the user's input (files, flags, frames).

The CLI prints these as a single line naming the problem and the fix, with no traceback; any
other exception is a bug and keeps its traceback. It lives in the runtime because the runtime is
the dependency leaf every other stage may import.
"""


class PoselectrError(Exception):
    """Bad input: the message says what was wrong and what to do."""


def first_line(e: BaseException) -> str:
    """The first line of a library's error message (ONNX Runtime's, OpenVINO's and OpenCV's go
    on with long C++ traces), or the exception's type name when it has no message."""
    text = str(e).strip()
    return text.splitlines()[0] if text else type(e).__name__
