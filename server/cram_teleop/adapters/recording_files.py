"""The recording folder: new session file names and the disk cap (`prune_recordings`)."""

from __future__ import annotations

import contextlib
import datetime as _dt
import logging
from pathlib import Path

__all__ = ["SESSION_GLOB", "new_session_path", "prune_recordings"]

log = logging.getLogger(__name__)

SESSION_GLOB = "session-*.mcap"


def new_session_path(data_dir: str | Path, when: _dt.datetime | None = None) -> Path:
    """A new file name in `data_dir` (created if needed): `session-YYYYmmdd-HHMMSS.mcap`,
    with `-2`, `-3`, ... appended if that name is taken."""
    data_dir = Path(data_dir)
    data_dir.mkdir(parents=True, exist_ok=True)
    when = when or _dt.datetime.now()
    stem = f"session-{when:%Y%m%d-%H%M%S}"
    path = data_dir / f"{stem}.mcap"
    k = 2
    while path.exists():
        path = data_dir / f"{stem}-{k}.mcap"
        k += 1
    return path


def prune_recordings(
    data_dir: str | Path, budget_bytes: int, keep: Path | None = None
) -> list[Path]:
    """Delete the oldest `session-*.mcap` files of `data_dir` (by modification time) until
    the others (all but `keep`) take at most `budget_bytes`. Returns the deleted paths."""
    files = []
    for path in Path(data_dir).glob(SESSION_GLOB):
        if keep is not None and path == keep:
            continue
        with contextlib.suppress(OSError):
            st = path.stat()
            files.append((st.st_mtime, path.name, path, st.st_size))
    files.sort()
    total = sum(f[3] for f in files)
    deleted = []
    for _, _, path, size in files:
        if total <= budget_bytes:
            break
        try:
            path.unlink()
        except OSError:
            log.warning("could not delete the old recording %s", path)
            continue
        total -= size
        deleted.append(path)
    if deleted:
        log.info("deleted %d old recording(s) to stay within the disk cap", len(deleted))
    return deleted
