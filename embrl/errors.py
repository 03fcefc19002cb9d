"""Errors the CLI turns into one `error: ...` line: InputError and ConfigError (what the user gave: a config key, a
file, a row, a field) exit 2; RunError (a run that cannot start or finish for a reason outside the input: a busy
output directory, an unreachable cluster, a deadline) exits 3."""


class InputError(ValueError):
    pass


class ConfigError(ValueError):
    """A config problem, with the dotted key it concerns; the CLI turns it into exit code 2."""


class RunError(RuntimeError):
    pass
