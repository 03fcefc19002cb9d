"""Running the CLI in-process the way a user's shell would see it (a subprocess per case would take minutes)."""

import contextlib
import io

from launch.cli import main


def run(*argv):
    """rc, stdout, stderr of `embrl ARGV...`."""
    err, out = io.StringIO(), io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(out):
        rc = main([str(a) for a in argv])
    return rc, out.getvalue(), err.getvalue()


def assert_clean(rc, err, expected):
    """An exit code among `expected`, no traceback, no raw ESC or BEL from input, and a failure ending in one
    `error: ...` line."""
    assert rc in expected, (rc, err[-2000:])
    assert "Traceback" not in err and "\x1b" not in err and "\x07" not in err, err[-2000:]
    if rc != 0:
        last = err.strip().splitlines()[-1]
        assert last.startswith("error: ") and len(last) < 2000, err[-2000:]
