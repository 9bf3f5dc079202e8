"""The ``cvtstream`` command line: parse, call a job of :mod:`cvtstream.pipeline`, print.

The only place that prints for people and exits. Exit codes: 0 everything read, 1 some input
failed or was damaged, 2 usage errors. Heavy modules are imported inside commands, so
``cvtstream --help`` answers at once.
"""

from cvtstream.cli import indexing, inputs, mapping, matching, reading, reporting, training
from cvtstream.cli.app import app, main

__all__ = ["app", "main"]

#: The commands, in the order ``--help`` lists them.
for _command in (
    reading.inspect,
    reading.scans,
    inputs.convert,
    inputs.synth,
    indexing.index,
    inputs.import_,
    indexing.run,
    matching.match,
    mapping.posegraph,
    mapping.poses,
    mapping.foxglove,
    reporting.report,
    training.train,
):
    app.command("import" if _command is inputs.import_ else None)(_command)
app.add_typer(training.weights_app, name="weights")
app.command()(training.export)
