"""Errors of the store that a user can act on (shown as one line by the CLI and the app)."""


class StorageError(Exception):
    """The store refused an operation: bad input, a missing item, a full disk."""


class NotFound(StorageError):
    """No such sample, turn, label set or adapter."""


class IntegrityProblem(StorageError):
    """The store's files and rows disagree (a tampered or missing blob)."""
