"""What several ``reflectvlm`` commands share."""

from __future__ import annotations

import argparse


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
