"""Errors in what the user gave (a file, a row, a field): the CLI prints the message alone and exits 2."""


class InputError(ValueError):
    pass
