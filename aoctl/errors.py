"""Error types shared by every layer; each carries a one-line message for the user."""


class AoctlError(Exception):
    """Base of errors that are reported to the user as one line, without a traceback."""


class InputError(AoctlError, ValueError):
    """Bad input: a file, an array, a configuration value or a message that cannot be used."""


class NotBuiltError(AoctlError):
    """A feature that is not built yet: it answers with this, never with a stand-in value."""
