"""Error types shared by every layer; each carries a one-line message for the user."""


class AoctlError(Exception):
    """Base of errors that are reported to the user as one line, without a traceback."""


class InputError(AoctlError, ValueError):
    """Bad input: a file, an array, a configuration value or a message that cannot be used."""


class Cancelled(Exception):
    """Work stopped because someone asked it to (a job's cancel, an abort, Ctrl-C in training), at a point
    where what was there before is restored or what was done is saved: the message says which."""


def describe_validation_error(error, flag: bool = False) -> str:
    """One line for the first problem of a pydantic ValidationError: 'where: what'.

    With `flag` the location is written as the command-line flag (`--max-iter`).
    """
    first = error.errors()[0]
    where = ".".join(str(x) for x in first.get("loc", ())) or "input"
    if flag:
        where = "--" + where.replace("_", "-")
    return f"{where}: {first['msg'].removeprefix('Value error, ')}"
