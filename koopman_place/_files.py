"""Atomic, durable file writes: the one writer every file of the library goes through."""

import os
import tempfile

__all__ = ["write_atomic"]


def _fsync_dir(folder):
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def write_atomic(path, data, *, prefix=".tmp.", suffix=".part", argument="path", mode=0o644):
    """Write `data` (bytes or str) to `path` atomically and durably.

    A temporary file in the same folder is written, fsynced and renamed over
    `path` (:func:`os.replace`), then the folder is fsynced: a reader sees
    the old file or the complete new one, never a part, and an interrupted
    write leaves only a temporary file named ``prefix...suffix``.

    Parameters
    ----------
    path : str or path-like
    data : bytes or str
    prefix, suffix : str
        Name of the temporary file (so that cleaners can recognise it).
    argument : str
        Name of the caller's argument, for error messages.
    mode : int
        Permissions of the written file.

    Raises
    ------
    ValueError
        If the folder does not exist.
    OSError
        If the folder is not writable (the message names `argument`).
    """
    if isinstance(data, str):
        data = data.encode()
    path = os.fspath(path)
    folder = os.path.dirname(os.path.abspath(path))
    if not os.path.isdir(folder):
        raise ValueError(f"{argument}: the folder {folder!r} does not exist")
    try:
        fd, tmp = tempfile.mkstemp(prefix=prefix, suffix=suffix, dir=folder)
    except OSError as exc:
        raise OSError(exc.errno, f"{argument}: cannot write in {folder!r}: {exc.strerror}") from exc
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.chmod(tmp, mode)
        os.replace(tmp, path)
    except BaseException:
        try:
            os.remove(tmp)
        except OSError:
            pass
        raise
    _fsync_dir(folder)
    return path
