"""The pipeline's own errors: a stage that cannot run, a run that cannot count, a stop."""

from __future__ import annotations

import signal

#: The signals that stop a run: Ctrl-C and SIGTERM, handled alike (files finished, status
#: ``interrupted``).
STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)


class StageError(RuntimeError):
    """A stage cannot run: missing inputs, bad data location; the message names what and where."""


class RunFailed(StageError):
    """The stages ran but the run cannot count as a success (e.g. its objective is not finite)."""


class Interrupted(KeyboardInterrupt):
    """The run was stopped by the user (Ctrl-C)."""


class Terminated(Interrupted):
    """The run was stopped by SIGTERM; handled like Ctrl-C (files finished, status ``interrupted``)."""
