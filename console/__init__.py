"""Operator console: the viser web app, the control loop and mode machine, the Rerun recorder, and the CLI."""
