"""Errors a user can act on: the CLI prints them as one message and exits non-zero."""


class UserError(Exception):
    """Bad input or configuration; the message names the field, the value and what is allowed."""
