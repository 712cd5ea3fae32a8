"""Where the package's data folders are: the installed package data, or the repository's top-level folders.

A wheel carries the repository's ``static/`` (the landing page) and ``models/`` (MJCF) as
``app/static`` and ``app/models`` (see setup.py). A checkout (editable install, or ``PYTHONPATH``
at the repository) has neither folder inside ``app/`` and uses the ones beside it.
"""

from __future__ import annotations

from pathlib import Path

APP_DIR = Path(__file__).resolve().parent
#: The repository's top-level folders that are installed as package data.
DATA_FOLDERS = ("static", "models")


def resource_dir(name: str) -> Path:
    """The folder ``name`` (one of DATA_FOLDERS): app/<name> when installed, else <repository>/<name>."""
    if name not in DATA_FOLDERS:
        raise ValueError(f"{name!r} is not one of the package's data folders {DATA_FOLDERS}")
    installed = APP_DIR / name
    return installed if installed.is_dir() else APP_DIR.parent / name
