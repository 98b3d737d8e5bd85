"""`python -m scanfleet` runs the CLI."""

from scanfleet.cli import app

app()
