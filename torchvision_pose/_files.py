"""Writing files so that a reader, or the next run after a crash, sees the old or the new content,
never half of one."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path


def atomic_write_text(path: Path, text: str, fsync: bool = True) -> None:
    """Write ``text`` to ``path`` through a temporary file in the same folder and ``os.replace``.

    A process stopped or killed meanwhile leaves the old file whole and no temporary file behind
    (one killed by SIGKILL may leave ``.{name}.*.tmp``); ``fsync=True`` also makes the new content
    survive a power cut once the call returns.
    """
    path = Path(path)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "w") as f:
            f.write(text)
            if fsync:
                f.flush()
                os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
