"""Errors in what the user gave (a config key, a file, a row, a field): the CLI prints the message alone and exits 2."""


class InputError(ValueError):
    pass


class ConfigError(ValueError):
    """A config problem, with the dotted key it concerns; the CLI turns it into exit code 2."""
