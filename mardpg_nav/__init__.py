"""MARDPG-Nav: the command-line wiring above the layers (sim, train, deploy, hil)."""

__version__ = "0.1.0"
