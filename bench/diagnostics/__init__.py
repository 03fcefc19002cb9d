"""One-off diagnostics behind measurements in docs/results/ (each run's README gives its command): not part of
`make bench`, kept so that those figures can be reproduced. Run as `python -m bench.diagnostics.NAME`."""
