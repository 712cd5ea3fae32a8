"""Where CMPs are stored: the data folder, the file names, and what happens to a file that is refused.

A stored CMP that cannot be used (corrupt, or made for another model) is never overwritten: it is
moved aside as ``<name>.stale`` (then ``.stale.1``, ``.stale.2``, ...), so every refused file stays
for inspection. Learning lives in app.learning, which uses these to load or learn.
"""

from __future__ import annotations

import logging
import os
import tempfile
from pathlib import Path

from app.cmp.primitive import CMP
from app.errors import ModelMismatchError, StorageError
from app.robot import Robot

#: The environment variable naming the data folder.
DATA_ENV = "BIMANUAL_CMP_DATA"
#: The default data folder: ``data/`` beside the package's parent (the repository in a checkout).
DEFAULT_DATA_DIR = Path(__file__).resolve().parent.parent.parent / "data"

log = logging.getLogger(__name__)


def data_dir(override: str | os.PathLike[str] | None = None) -> Path:
    """The data folder: the override, else $BIMANUAL_CMP_DATA, else ``<repo>/data``; created if missing.

    Raises:
        StorageError: the folder cannot be created or written.
    """
    return writable_folder(Path(override or os.environ.get(DATA_ENV) or DEFAULT_DATA_DIR).expanduser(), "data folder")


def writable_folder(path: Path, what: str = "folder") -> Path:
    """Create the folder if needed and check that a file can be written there.

    Raises:
        StorageError: it cannot be created or written (the message names it as ``what``).
    """
    try:
        path.mkdir(parents=True, exist_ok=True)
        # A probe of its own (a unique name): processes that check one folder at once must not
        # remove each other's probe.
        with tempfile.NamedTemporaryFile(dir=path, prefix=".write-test-"):
            pass
    except OSError as exc:
        raise StorageError(f"{what} {path.name or path} is not writable: {exc.strerror or exc}") from exc
    return path


def cmp_filename(load_kg: float, redundant: bool) -> str:
    """The stored CMP's file name for a load and an arm variant."""
    return f"cmp_{'7dof' if redundant else '6dof'}_{load_kg:.2f}kg.npz"


def move_aside(path: Path) -> Path:
    """Rename a refused file to the first free ``<name>.stale[.N]`` beside it; returns the new path."""
    stale = path.with_name(path.name + ".stale")
    n = 0
    while stale.exists():
        n += 1
        stale = path.with_name(f"{path.name}.stale.{n}")
    os.replace(path, stale)
    return stale


def load_stored(path: Path, robot: Robot) -> CMP | None:
    """The CMP stored at ``path`` for this robot's model, or None if there is none or it is refused.

    A refused file (unreadable, corrupt, or made for another model) is moved aside (move_aside) and
    the reason logged; the caller then learns anew.
    """
    if not path.exists():
        return None
    try:
        return CMP.load(path, expected_model_hash=robot.model_hash)
    except (StorageError, ModelMismatchError) as exc:
        stale = move_aside(path)
        log.warning("stored CMP %s refused (%s); moved to %s", path.name, exc, stale.name)
        return None
