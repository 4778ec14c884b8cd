"""What several ``reflectvlm`` commands share."""

from __future__ import annotations

import argparse
import os
import shlex
import signal
import sys
import threading


def service_call_options() -> dict:
    """Timeouts, retries and the bearer token of a command's calls to the services: the
    orchestrator's (``REFLECTVLM_ORCH_SERVICE_*``), which the command stands in for."""
    from services.common.settings import SettingsError, load_settings

    from ..settings import OrchestratorSettings

    try:
        return load_settings(OrchestratorSettings).client_options()
    except SettingsError as exc:
        raise SystemExit(str(exc)) from exc


class DefaultsHelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """``--help`` says each option's default: appended unless its help says it already;
    ``off`` for a switch, ``none`` for an option that is not given by default, and which
    options are required."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        if "default" in text or not action.option_strings or action.default is argparse.SUPPRESS:
            return text
        if action.required:
            return f"{text} (required)"
        if action.nargs == 0:
            shown = "off"
        elif action.default is None or action.default == []:
            shown = "none"
        else:
            shown = "%(default)s"
        return f"{text} (default: {shown})"


class StopOnSignals:
    """While a command runs, SIGINT (Ctrl-C) and SIGTERM stop it: the first sets
    ``stop`` and says ``stopping`` on stderr (the command schedules nothing new and
    lets what runs finish, or stops at its next safe point), the second says
    ``cutting`` and raises KeyboardInterrupt (cut now). ``signum`` is the first
    signal (exit with ``128 + signum``). A SIGINT the process inherited ignored (a
    background job of a script) stays ignored."""

    def __init__(self, stop: threading.Event, stopping: str, cutting: str) -> None:
        self.stop, self.stopping, self.cutting = stop, stopping, cutting
        self.signum: int | None = None
        self._previous: dict[int, object] = {}

    def __enter__(self) -> StopOnSignals:
        if threading.current_thread() is not threading.main_thread():
            return self  # only the main thread may set handlers; the caller's own stay
        for sig in (signal.SIGINT, signal.SIGTERM):
            if sig == signal.SIGINT and signal.getsignal(sig) == signal.SIG_IGN:
                continue
            self._previous[sig] = signal.signal(sig, self._handle)
        return self

    def __exit__(self, *_exc: object) -> None:
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)

    @property
    def exit_code(self) -> int:
        """``128 + signum`` of the first signal, 0 when none came."""
        return 128 + self.signum if self.signum else 0

    def _handle(self, signum: int, _frame: object) -> None:
        name = signal.Signals(signum).name
        if self.signum is None:
            self.signum = signum
            self.stop.set()
            say(f"\n{name}: {self.stopping}\n")
            return
        say(f"\n{name} again: {self.cutting}\n")
        raise KeyboardInterrupt


def say(text: str) -> None:
    """Write to stderr from a signal handler (no buffered stream that may be mid-write)."""
    try:
        os.write(sys.stderr.fileno(), text.encode())
    except (OSError, ValueError):
        pass


def same_command(command: str, fallback: str) -> str:
    """This command line, to run again (``reflectvlm <command> ...``) when this process
    was started as that command; else ``fallback`` (called in process, say)."""
    argv = sys.argv[1:]
    if argv[:1] == [command]:
        return shlex.join(["reflectvlm", *argv])
    return fallback
