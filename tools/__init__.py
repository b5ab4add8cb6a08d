"""Project tools (not shipped): run them from the repository root as `python -m tools.NAME`."""
