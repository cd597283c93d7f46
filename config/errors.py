"""The one exception type for invalid input (profiles, arguments, files): the CLI exits 2 on it;
and `printable`, which escapes the control characters of a name before it is shown."""


class InputError(ValueError):
    """Invalid input; the message is one line per problem, each naming the field or file."""


def printable(text: str) -> str:
    """`text` with its control characters (a newline, an escape sequence, a carriage return)
    written as escapes (`\\n`, `\\x1b`), so that a name cannot forge or hide output."""
    return "".join(
        ch if ch.isprintable() else ch.encode("unicode_escape").decode("ascii") for ch in text
    )
