"""A stop request (Ctrl-C, SIGTERM) that a library cannot swallow.

CasADi catches the KeyboardInterrupt of a Ctrl-C inside IPOPT and reports a failed solve
(``NonIpopt_Exception_Thrown``), and code run while a native call is building may drop it: the
command then went on, or wrote its result anyway (issue 18, row 17). :class:`Watch` notes the
signal itself, so that the command can ask before it writes anything.
"""

from __future__ import annotations

import os
import signal

from planner.errors import PlannerError


class Watch:
    """Within ``with Watch("optimize") as w``: SIGINT / SIGTERM raise KeyboardInterrupt as usual
    and are remembered; ``w.check(kept)`` raises one line (exit 130) if one came, whoever caught it."""

    def __init__(self, what: str, kept: str = "nothing written"):
        self.what = what
        self.kept = kept  # what an interrupt leaves as it was, said in its line
        self.hit: str | None = None
        self._old: dict = {}

    def __enter__(self) -> "Watch":
        for sig in (signal.SIGINT, signal.SIGTERM):
            try:
                self._old[sig] = signal.signal(sig, self._handle)
            except ValueError:  # not the main thread: no handler, nothing to note
                pass
        return self

    def _handle(self, signum, frame):
        if self.hit is not None:
            # A second one: a native solver checks for the first only between its iterations
            # (seconds on a large plate); every artefact is renamed into place whole, so nothing
            # is half-written by leaving now.
            os.write(2, f"planner: {self.what}: interrupted again: stopped at once; {self.kept}\n".encode())
            os._exit(130)
        self.hit = signal.Signals(signum).name
        raise KeyboardInterrupt

    def __exit__(self, exc_type, exc, tb):
        for sig, old in self._old.items():
            signal.signal(sig, old)
        if exc_type is not None and self.hit is not None and not (isinstance(exc, PlannerError)
                                                                 and exc.exit_code == 130):
            # a KeyboardInterrupt, or the error a library made of it (a failed solve): the interrupt it was
            raise PlannerError(self._line(self.kept), exit_code=130) from None
        return False

    def check(self, kept: str) -> None:
        """Raise the stop as one line (exit 130) if a signal came; ``kept`` says what is left as it was."""
        if self.hit is not None:
            raise PlannerError(self._line(kept), exit_code=130)

    def _line(self, kept: str) -> str:
        how = "Ctrl-C" if self.hit == "SIGINT" else self.hit
        return f"{self.what}: interrupted ({how}){'; ' + kept if kept else ''}"
