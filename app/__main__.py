"""Command line: ``python -m app {learn,experiment,table,bench,serve}``."""

from __future__ import annotations

from app.cli import main

if __name__ == "__main__":
    raise SystemExit(main())
